"""DTU protocol: mask culling with all views, then the DTU Chamfer distance (millimetres).

Follows ``../shared/docs/eval_protocols.md`` section 3 (MonoSDF's ``dtu_eval``, itself from
DTUeval-python), re-implemented vectorised:

1. :func:`cull_dtu` (meshes; MonoSDF's ``cull_scan``) -- a vertex survives iff it falls inside the
   12-px-dilated object mask of every view in whose image it projects (points projecting outside an image
   are not removed by that view); faces survive iff their three vertices do.  All cameras of
   ``cameras.npz`` (49 on DTU) are used, also for the 3-view setting.  Masks are read as the reference
   reads them (3-channel 8-bit, channel 0); the mesh as ``trimesh.load`` gives it (duplicate vertices
   merged).  Point clouds are not culled by default: the reference scores them as they are
   (``eval.py --mode pcd``); culling them too is an option, named as a departure in the output.
2. :func:`dtu_chamfer` -- densify a mesh at 0.2 mm (vertices plus a barycentric grid per triangle),
   radius-downsample at 0.2 mm in a seeded random order, keep the points inside the bounding box (BB_min
   - 60, BB_max + 120 mm) and, for accuracy, inside the observation mask; accuracy = mean distance to the
   GT points, completeness = mean distance of the GT points above the ground plane to the BB-filtered
   points; distances >= 20 mm are dropped (not clipped); Chamfer = (acc + comp) / 2.

Data layout (MonoSDF/IDR; NeuS ``cameras_sphere.npz`` + ``image/`` + ``mask/`` works the same)::

    DATA/scan{N}/cameras.npz | cameras_sphere.npz   world_mat_i, scale_mat_i (i = 0..48)
    DATA/scan{N}/image/*.png                       1600x1200 images (sorted = camera index)
    DATA/scan{N}/mask/*.png                        object masks (sorted = camera index)
    GT/ObsMask/ObsMask{N}_10.mat                   ObsMask (3-D bool), BB (2x3), Res
    GT/ObsMask/Plane{N}.mat                        P (ground plane, 4 numbers)
    GT/Points/stl/stl{NNN}_total.ply               GT structured-light points (mm)
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from murre.benchmarks.base import SceneSpec, geometry_file, gt_root
from murre.evaluation.common import EvaluationError, Geometry, NpzCameras, compact, load_geometry, merge_duplicate_vertices, read_npz_cameras, save_geometry
from murre.evaluation.metrics import nn_distances
from murre.scene.importers import import_monosdf, import_neus

__all__ = ["DTU_SCANS", "DTU_VIEWS", "DTUGroundTruth", "load_dtu_gt", "read_dtu_mask", "load_dtu_masks", "dilate_mask",
           "cull_dtu", "densify_mesh", "radius_downsample", "dtu_chamfer", "evaluate_dtu_scene",
           "find_cameras_file", "resolve_cull"]

DTU_SCANS = (24, 37, 40, 55, 63, 65, 69, 83, 97, 105, 106, 110, 114, 118, 122)
#: PixelNeRF/RegNeRF sparse-view order; 3 views = the first three (indices into the sorted image list).
DTU_VIEWS = (25, 22, 28, 40, 44, 48, 0, 8, 13)


# ----------------------------------------------------------------------------------------------------
# inputs


def find_cameras_file(scan_dir: Path | str) -> Path:
    scan_dir = Path(scan_dir)
    for name in ("cameras.npz", "cameras_sphere.npz"):
        if (scan_dir / name).is_file():
            return scan_dir / name
    raise EvaluationError(f"{scan_dir}: neither cameras.npz nor cameras_sphere.npz found")


def _sorted_pngs(d: Path) -> list[Path]:
    if not d.is_dir():
        raise EvaluationError(f"{d}: folder does not exist")
    files = sorted(p for p in d.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg") and not p.name.startswith("."))
    if not files:
        raise EvaluationError(f"{d}: no mask images")
    return files


def dilate_mask(mask: np.ndarray, radius: int) -> np.ndarray:
    """Binary dilation by a disk of ``radius`` pixels (the disk holds the offsets with dx^2 + dy^2 <= r^2)."""
    import cv2

    mask = np.asarray(mask, bool)
    if radius <= 0:
        return mask.copy()
    r = int(radius)
    y, x = np.mgrid[-r:r + 1, -r:r + 1]
    kernel = ((x * x + y * y) <= r * r).astype(np.uint8)
    return cv2.dilate(mask.astype(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0


def read_dtu_mask(path: Path | str) -> np.ndarray:
    """One object mask as the reference reads it: ``cv2.imread`` with its default flag (3-channel, 8-bit:
    grey masks are replicated, 16-bit ones scaled by 1/256 and rounded, alpha dropped), channel 0 (blue),
    any nonzero value = foreground."""
    import cv2

    m = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if m is None:
        raise EvaluationError(f"{path}: cannot read mask")
    return m[..., 0] > 0


def load_dtu_masks(mask_dir: Path | str, dilation: int = 12) -> list[np.ndarray]:
    """Object masks in sorted order (:func:`read_dtu_mask`), dilated by a disk of ``dilation`` px."""
    return [dilate_mask(read_dtu_mask(p), dilation) for p in _sorted_pngs(Path(mask_dir))]


@dataclass
class DTUGroundTruth:
    obs_mask: np.ndarray  # (X, Y, Z) bool
    bb: np.ndarray  # (2, 3): min, max
    res: float
    plane: np.ndarray  # (4,)
    points: np.ndarray  # (N, 3) GT STL points, mm


def _loadmat(path: Path) -> dict:
    """A MATLAB file read with scipy; a truncated or corrupt one is an error naming it."""
    import scipy.io

    try:
        return scipy.io.loadmat(str(path))
    except (ValueError, OSError, EOFError, TypeError, KeyError, IndexError) as e:  # scipy's errors on bad data
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise EvaluationError(f"{path}: cannot read DTU ground truth ({msg}): truncated or corrupt") from None


def load_dtu_gt(gt_root: Path | str, scan: int) -> DTUGroundTruth:
    """Official DTU evaluation files for one scan (see the module docstring for the layout)."""
    gt_root = Path(gt_root)
    obs = gt_root / "ObsMask" / f"ObsMask{scan}_10.mat"
    plane = gt_root / "ObsMask" / f"Plane{scan}.mat"
    stl = gt_root / "Points" / "stl" / f"stl{scan:03d}_total.ply"
    for p in (obs, plane, stl):
        if not p.is_file():
            raise EvaluationError(f"{p}: DTU ground-truth file does not exist")
    m = _loadmat(obs)
    for k in ("ObsMask", "BB", "Res"):
        if k not in m:
            raise EvaluationError(f"{obs}: key {k!r} missing")
    P = _loadmat(plane)
    if "P" not in P:
        raise EvaluationError(f"{plane}: key 'P' missing")
    return DTUGroundTruth(obs_mask=np.asarray(m["ObsMask"]).astype(bool), bb=np.asarray(m["BB"], np.float64).reshape(2, 3),
                          res=float(np.asarray(m["Res"]).ravel()[0]), plane=np.asarray(P["P"], np.float64).ravel()[:4],
                          points=load_geometry(stl, what="DTU ground-truth points").vertices)


# ----------------------------------------------------------------------------------------------------
# step 1: culling


def cull_dtu(geom: Geometry, cameras: NpzCameras, masks: Sequence[np.ndarray], normalized: bool = True,
             views: Sequence[int] | None = None, eps: float = 1e-6) -> Geometry:
    """Remove vertices outside the (dilated) masks of the views they project into; faces need all three
    vertices.  ``normalized``: the geometry is in the npz's normalised frame (P = world_mat @ scale_mat),
    else in world (mm, P = world_mat).  Returns the culled geometry in the *same* frame.
    """
    views = list(range(len(cameras))) if views is None else list(views)
    if len(masks) < len(cameras) and views is None:
        raise EvaluationError(f"{len(cameras)} cameras but {len(masks)} masks")
    V = geom.vertices
    Xh = np.concatenate([V, np.ones((len(V), 1))], 1)
    keep = np.ones(len(V), bool)
    for i in views:
        K, w2c = cameras.camera(i, normalized)
        mask = masks[i]
        H, W = mask.shape
        p = Xh @ (K @ w2c).T
        u = p[:, 0] / (p[:, 2] + eps)
        v = p[:, 1] / (p[:, 2] + eps)
        # the reference normalises to [-1, 1] with align_corners=True and keeps |.| < 1 strictly,
        # i.e. 0 < u < W-1; nearest lookup = rint
        inside = (u > 0) & (u < W - 1) & (v > 0) & (v < H - 1)
        hit = np.zeros(len(V), bool)
        ui = np.rint(u[inside]).astype(np.int64)
        vi = np.rint(v[inside]).astype(np.int64)
        hit[inside] = mask[vi, ui]
        keep &= hit | ~inside
    return compact(geom, keep)


# ----------------------------------------------------------------------------------------------------
# step 2: chamfer


def densify_mesh(vertices: np.ndarray, faces: np.ndarray, density: float = 0.2, chunk: int = 200_000) -> np.ndarray:
    """Mesh vertices plus, per non-degenerate triangle, a barycentric grid whose step makes the samples
    about ``density`` apart: thr = density * sqrt(l1 l2 / |e1 x e2|), n_k = floor(l_k / thr), samples
    ((i + .5) / n1, (j + .5) / n2) for i <= n1, j <= n2 with a sum < 1."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64).reshape(-1, 3)
    out = [V]
    for s in range(0, len(F), chunk):
        f = F[s:s + chunk]
        v0 = V[f[:, 0]]
        e1, e2 = V[f[:, 1]] - v0, V[f[:, 2]] - v0
        l1, l2 = np.linalg.norm(e1, axis=1), np.linalg.norm(e2, axis=1)
        a2 = np.linalg.norm(np.cross(e1, e2), axis=1)
        ok = a2 > 0
        v0, e1, e2, l1, l2, a2 = v0[ok], e1[ok], e2[ok], l1[ok], l2[ok], a2[ok]
        thr = density * np.sqrt(l1 * l2 / a2)
        n1, n2 = np.floor(l1 / thr), np.floor(l2 / thr)
        cnt = ((n1 + 1) * (n2 + 1)).astype(np.int64)
        # do it in sub-chunks bounded by the number of grid points
        start = 0
        csum = np.cumsum(cnt)
        while start < len(cnt):
            base = csum[start - 1] if start else 0
            stop = int(np.searchsorted(csum, base + 5_000_000, side="right"))
            stop = max(stop, start + 1)
            c = cnt[start:stop]
            tri = np.repeat(np.arange(start, stop), c)
            off = np.repeat(np.cumsum(c) - c, c)
            local = np.arange(int(c.sum())) - off
            m2 = (n2[tri] + 1).astype(np.int64)
            i, j = local // m2, local % m2
            a = (i + 0.5) / np.maximum(n1[tri], 1e-7)
            b = (j + 0.5) / np.maximum(n2[tri], 1e-7)
            k = (a + b) < 1
            tri, a, b = tri[k], a[k], b[k]
            out.append(v0[tri] + a[:, None] * e1[tri] + b[:, None] * e2[tri])
            start = stop
    return np.concatenate(out, 0)


def radius_downsample(points: np.ndarray, radius: float, seed: int = 0) -> np.ndarray:
    """Greedy radius downsampling in a seeded random order: walking through the shuffled points, a point
    still alive keeps itself and removes every other point within ``radius``.

    Exactly that sequential rule, computed in parallel rounds over the neighbour pairs: a point is kept
    once all its earlier neighbours are removed, and removed once one of them is kept.
    """
    from scipy.spatial import cKDTree

    P = np.asarray(points, np.float64).reshape(-1, 3)
    n = len(P)
    if n == 0:
        return P.copy()
    P = P[np.random.default_rng(seed).permutation(n)]
    pairs = cKDTree(P).query_pairs(float(radius), output_type="ndarray")  # i < j: i comes first
    state = np.zeros(n, np.int8)  # 0 undecided, 1 kept, -1 removed
    e, l = pairs[:, 0].astype(np.int64), pairs[:, 1].astype(np.int64)
    while True:
        und = state == 0
        if not und.any():
            break
        kept_before = np.bincount(l, weights=(state[e] == 1), minlength=n) > 0
        alive_before = np.bincount(l, weights=(state[e] != -1), minlength=n)
        state[und & kept_before] = -1
        state[und & ~kept_before & (alive_before == 0)] = 1
        live = state[l] == 0  # pairs still able to decide something
        e, l = e[live], l[live]
    return P[state == 1]


def dtu_chamfer(geom: Geometry | np.ndarray, gt: DTUGroundTruth, density: float = 0.2, patch: float = 60.0,
                max_dist: float = 20.0, seed: int = 0) -> dict:
    """DTU accuracy / completeness / Chamfer (mm) of a world-frame (mm) mesh or point cloud."""
    if isinstance(geom, np.ndarray):
        geom = Geometry(geom, None)
    pts = densify_mesh(geom.vertices, geom.faces, density) if geom.is_mesh else geom.vertices
    down = radius_downsample(pts, density, seed=seed)
    lo, hi = gt.bb[0], gt.bb[1]
    inb = np.all((down >= lo - patch) & (down < hi + 2 * patch), axis=1)
    data_in = down[inb]
    grid = np.rint((data_in - lo) / gt.res).astype(np.int64)
    in_grid = np.all((grid >= 0) & (grid < np.array(gt.obs_mask.shape)), axis=1)
    g = grid[in_grid]
    in_obs = gt.obs_mask[g[:, 0], g[:, 1], g[:, 2]]
    data_obs = data_in[in_grid][in_obs]

    d2s = nn_distances(data_obs, gt.points)
    above = np.concatenate([gt.points, np.ones((len(gt.points), 1))], 1) @ gt.plane > 0
    s2d = nn_distances(gt.points[above], data_in)
    acc_d, comp_d = d2s[d2s < max_dist], s2d[s2d < max_dist]
    acc = float(acc_d.mean()) if acc_d.size else float("nan")
    comp = float(comp_d.mean()) if comp_d.size else float("nan")
    return {"accuracy": acc, "completeness": comp, "chamfer": 0.5 * (acc + comp),
            "num_points": int(len(pts)), "num_downsampled": int(len(down)), "num_in_bb": int(len(data_in)),
            "num_in_obs": int(len(data_obs)), "num_gt_above_plane": int(above.sum()),
            "acc_inlier_frac": float(acc_d.size / max(d2s.size, 1)),
            "comp_inlier_frac": float(comp_d.size / max(s2d.size, 1))}


def resolve_cull(cull: bool | str, is_mesh: bool) -> tuple[bool, str | None]:
    """(cull or not, the departure from the reference it makes or None).  The reference culls meshes by the
    masks (MonoSDF's ``cull_scan``) and scores point clouds as they are (``eval.py --mode pcd``);
    ``cull="auto"`` follows it for either geometry."""
    if isinstance(cull, str):
        c = cull.strip().lower()
        if c == "auto":
            return is_mesh, None
        if c not in ("true", "false"):
            raise EvaluationError(f"DTU cull must be 'auto', true or false, got {cull!r}")
        cull = c == "true"
    cull = bool(cull)
    if cull and not is_mesh:
        return True, "point cloud culled by the dilated masks (cull=true; the reference's pcd mode does not cull)"
    if not cull and is_mesh:
        return False, "mesh not culled (cull=false; the reference culls meshes by the dilated masks)"
    return cull, None


def evaluate_dtu_scene(pred_path: Path | str, scan_dir: Path | str, gt_root: Path | str, scan: int,
                       mesh_space: str = "normalized", mask_dilation: int = 12, density: float = 0.2,
                       patch: float = 60.0, max_dist: float = 20.0, seed: int = 0, cull: bool | str = "auto",
                       save_culled: Path | str | None = None) -> dict:
    """Cull and score one scan.  ``mesh_space``: ``normalized`` (the npz's unit-sphere frame, as MonoSDF
    meshes and murre reconstructions of imported scenes) or ``world`` (mm).  ``cull``: ``auto`` (the
    reference: meshes are culled by the masks, point clouds are not), ``True`` or ``False``; a choice
    that differs from the reference is listed in the result's ``departures``.  A culled mesh is loaded as
    the reference's ``trimesh.load`` sees it (duplicate vertices merged, unused vertices dropped)."""
    if mesh_space not in ("normalized", "world"):
        raise ValueError(f"mesh_space must be 'normalized' or 'world', got {mesh_space!r}")
    scan_dir = Path(scan_dir)
    geom = load_geometry(pred_path, what="reconstruction")
    do_cull, departure = resolve_cull(cull, geom.is_mesh)
    n_in = len(geom.vertices)
    if do_cull and geom.is_mesh:
        geom = merge_duplicate_vertices(geom)
    cams = read_npz_cameras(find_cameras_file(scan_dir))
    normalized = mesh_space == "normalized"
    n_loaded = len(geom.vertices)
    if do_cull:
        masks = load_dtu_masks(scan_dir / "mask", mask_dilation)
        if len(masks) != len(cams):
            raise EvaluationError(f"{scan_dir}: {len(cams)} cameras but {len(masks)} masks")
        geom = cull_dtu(geom, cams, masks, normalized=normalized)
    if normalized:
        geom = geom.transformed(cams.scale_mat)
    if save_culled is not None:
        save_geometry(save_culled, geom)
    gt = load_dtu_gt(gt_root, scan)
    m = dtu_chamfer(geom, gt, density=density, patch=patch, max_dist=max_dist, seed=seed)
    m.update(num_input_vertices=int(n_in), num_removed_by_merge=int(n_in - n_loaded),
             num_culled_vertices=int(len(geom.vertices)), geometry="mesh" if geom.is_mesh else "points",
             culled=bool(do_cull), departures=[departure] if departure else [])
    return m


# ----------------------------------------------------------------------------------------------------
# the driver's hooks: scenes, scoring, known views (murre.benchmarks.harness)


def specs(cfg: dict, keys: list) -> list[SceneSpec]:
    """The DTU scenes named by ``keys`` (the config's scene list)."""
    root = Path(cfg["data_root"])
    out = []
    for k in keys:
        m = re.fullmatch(r"(?:scan)?(\d+)", str(k))
        if not m:
            raise EvaluationError(f"DTU scene {k!r}: expected scan<N>")
        n = int(m.group(1))
        out.append(SceneSpec(f"scan{n}", f"scan{n}", root / f"scan{n}", {"scan": n}))
    return out


def score(cfg: dict, spec: SceneSpec, pred: Path, ctx: dict) -> dict:
    """Score one DTU scene's prediction with the protocol in ``cfg.benchmark.protocol``."""
    p = cfg["benchmark"]["protocol"]
    return evaluate_dtu_scene(geometry_file(cfg, pred), spec.data_dir, gt_root(cfg), spec.extra["scan"],
                              mesh_space=p["mesh_space"], mask_dilation=p["mask_dilation"], density=p["density"],
                              patch=p["patch"], max_dist=p["max_dist"], seed=cfg["seed"], cull=p["cull"])


def views(cfg: dict, spec: SceneSpec):
    """(known views, image folder) of one DTU scene, for ``run=true`` (``benchmark.prepare``)."""
    pp = cfg["benchmark"]["prepare"]
    normalized = cfg["benchmark"]["protocol"]["mesh_space"] == "normalized"
    npz = find_cameras_file(spec.data_dir)
    full = spec.data_dir / "image"
    imp = import_neus if npz.name == "cameras_sphere.npz" else import_monosdf
    if pp["images"] == "full" or (pp["images"] == "auto" and full.is_dir()):
        views, image_dir = imp(npz, image_dir=full, normalize=normalized), full
    else:  # MonoSDF's 384x384 *_rgb.png crops of the 1600x1200 originals
        views, image_dir = imp(npz, image_dir=spec.data_dir, normalize=normalized,
                               source_size=tuple(pp["source_size"])), spec.data_dir
    sel = [int(i) for i in cfg["benchmark"]["protocol"]["views"]]
    if max(sel) >= len(views):
        raise EvaluationError(f"{npz}: view {max(sel)} requested but only {len(views)} cameras")
    return [views[i] for i in sel], image_dir
