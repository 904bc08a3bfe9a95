"""What the SfM options do downstream: per scene and option value, the sparse points, the KNN-densified depth
against the sensor / ground-truth depth, and the F-score of the KNN-baseline mesh against a reference mesh.

``scripts/bench_sfm.py`` parses the arguments and prints what :func:`run_bench` returns.  Each knob is swept
one at a time around the package's defaults (:data:`SWEEPS`), for the SIFT matcher (``sfm.matcher=auto``) and
the dense one (``sfm.matcher=dense``); every run is a full :func:`murre.reconstruct.reconstruct` with the KNN
baseline depth (``depth.source=baseline``) and TSDF fusion, in a work folder per scene and matching setting,
so the SfM stage cache re-runs only the triangulation when only a triangulation option changes.  Results are
kept per run in ``WORK/<scene>/results/`` (keyed by the run's explicit option values): a rerun with the same
``--work`` measures only what is new.

Scenes (:func:`prepare_scene`; the real ones are skipped when ``data`` lacks them):

``fountain``     fountain_small, 33 views, known poses; AbsRel vs the PrimeSense depth (paired by sorted order),
                 F at 2 and 5 cm vs ``mesh.ply`` (TSDF 1 cm)
``redkitchen``   7-Scenes redkitchen, 50 frames, colour K 525; AbsRel vs the Kinect depth (not registered to
                 the colour camera: a floor under every value), F at 5 cm vs a TSDF (2 cm) of the sensor depth
``temple``       Middlebury templeSparseRing, 16 views, exact calibration, no depth: AbsRel at held-out reference
                 points (:func:`heldout_absrel`; the points of a SIFT triangulation of the 16 views seen by >= 3
                 views, triangulation angle >= 10 deg, reprojection error <= 1 px), and the densified depths'
                 agreement between neighbouring views inside the README's bounding box (shown, not judged)
``dtu3``         DTU scan24 (MonoSDF crops), views 22/25/28, no geometry: AbsRel at held-out reference points
                 of a SIFT reconstruction of all 49 views (tracks >= 4 views, triangulation angle >= 10 deg,
                 reprojection error <= 1 px) observed in the view
``dtu10``        the same, views 0, 5, ..., 45
``synthetic``    murre.scene.synthetic object scene, 8 views 320x240, exact depth and mesh
``synthetic3``   murre.scene.synthetic object scene, 3 views 384x384 over 105 deg, exact depth and mesh
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from murre.core.atomic import atomic_json
from murre.core.bench import cpu_model, load_text, markdown_table, simd_level
from murre.core.errors import UsageError
from murre.core.fingerprint import fingerprint
from murre.depth.baseline import baseline_depth
from murre.depth.predict import depth_files
from murre.depth.sparse import load_view_points, sparse_path
from murre.fusion import FusionView, TsdfOptions, fuse_tsdf, scene_bounds
from murre.fusion.views import read_depth_file
from murre.reconstruct import load_config, reconstruct
from murre.scene import opencv_to_colmap_K, read_model, views_from_reconstruction, write_known_model
from murre.scene.importers import import_7scenes, import_cameras, import_scene, populate_scene_images, read_intrinsics
from murre.scene.synthetic import SyntheticSceneConfig, generate_scene, load_synthetic_scene
from murre.sfm import SfmOptions, load_sfm, run_sfm
from murre.sfm.dense import auto_grid_rule
from murre.sfm.reconstruction import auto_angle_rule, point_triangulation_angles

__all__ = ["sensor_reference", "SCENES", "SWEEPS", "BenchScene", "Run", "prepare_scene", "run_variant", "run_bench", "choice_rows",
           "results_table"]

BENCH_VERSION = 1  # bump when a measurement changes, so cached results are not reused
SCENES = ("fountain", "redkitchen", "temple", "dtu3", "dtu10", "synthetic", "synthetic3")

# knob -> values swept (one knob at a time, the others at the package default), per matcher
SWEEPS: dict[str, dict[str, list]] = {
    "sift": {"min_triangulation_angle": [1.5, 3.0, 5.0, "auto"], "two_view_tracks": [True, False]},
    # dense.grid_step: "auto" (0), or grid cells along the images' longest side (step = longest side / cells,
    # rounded, >= 2); the automatic grid is 80 cells, or 160 where the 80-cell points are precise
    "dense": {"min_triangulation_angle": [1.5, 5.0, "auto"], "two_view_tracks": [True, False],
              "dense.grid_step": ["auto", 80, 120, 160],
              "dense.num_neighbors": [4, 8, 12, 16]},
}
TRIANGULATION_KNOBS = ("min_triangulation_angle", "two_view_tracks")  # the rest changes the matching
HOLDOUT_FOLDS = 5  # heldout_absrel: a fifth of the reference points held out at a time
HOLDOUT_RADIUS_PX = 2.0  # ... and the view's own points within 2 px of them left out


@dataclass
class BenchScene:
    name: str
    folder: Path
    depth: Callable[[str], np.ndarray] | None = None  # view name -> reference depth (scene units, 0 = none)
    points: Callable[[str], tuple] | None = None  # view name -> (u, v, z) reference points (COLMAP pixels)
    box: tuple | None = None  # (lo, hi) world box of the object: depth agreement between views inside it
    holdout: bool = False  # AbsRel at the reference points held out of the densification (heldout_absrel)
    mesh: Path | None = None
    voxel: float | None = None  # TSDF voxel of the baseline mesh (None: the fusion's automatic one)
    thresholds: list = field(default_factory=list)  # F-score thresholds; the first one is the criterion's
    note: str = ""


@dataclass
class Run:
    scene: str
    matcher: str  # sift | dense
    knob: str
    value: object
    options: dict  # the explicit sfm options of the run (dotted keys)
    metrics: dict


def _dtu_views(src: Path, keep_idx) -> list:
    views = import_cameras("monosdf", src / "cameras.npz", image_dir=src, source_size=(1600, 1200))
    names = sorted(v.name for v in views)
    keep = {names[i] for i in keep_idx}
    return [v for v in views if v.name in keep]


def _known_scene(folder: Path, views, src: Path) -> None:
    if not (folder / "sparse" / "0").is_dir():
        write_known_model(folder, views)
        populate_scene_images(folder, views, src)


def sensor_reference(src: Path, out: Path, voxel: float = 0.02) -> Path:
    """redkitchen's reference mesh: a TSDF of the Kinect depth with the depth camera's K and the poses, written to
    ``out`` (kept: a later call returns it).  The real-data fusion test scores against the same reference."""
    import cv2  # lazy: cv2

    if out.is_file():
        return out
    K = opencv_to_colmap_K(read_intrinsics(src / "camera-intrinsics.txt"))
    ddir = out.parent / "sensor_depth"
    ddir.mkdir(parents=True, exist_ok=True)
    views, centers = [], []
    for v in import_7scenes(src):
        png = cv2.imread(str(src / v.name.replace(".color.jpg", ".depth.png")), cv2.IMREAD_UNCHANGED)
        d = png.astype(np.float32) / 1000.0
        d[(png == 0) | (png == 65535)] = 0
        p = ddir / f"{v.name}.npy"
        np.save(p, d)
        views.append(FusionView(v.name, 640, 480, K, v.cam_from_world, p, image_path=src / v.name))
        centers.append(views[-1].center)
    pts = np.concatenate([np.asarray(centers) + dz for dz in np.eye(3) * 1.5])
    mesh = fuse_tsdf(views, scene_bounds(pts, 0.0), TsdfOptions(voxel_size=voxel, depth_max=4.0, trunc_voxels=4,
                                                                uncertainty_weights=False),
                     log=lambda s: None, progress=False)
    mesh.write(out)
    return out


def _reference_points(folder: Path, work: Path, options: SfmOptions, min_track: int, log, what: str) -> dict:
    """Per view: (u, v, z) of the well-triangulated points of a SIFT reconstruction of ``folder`` (known poses):
    track >= ``min_track`` views, triangulation angle >= 10 deg, reprojection error <= 1 px.  Cached in ``work``."""
    cache = work / "reference_points.npz"
    if not cache.is_file():
        log(f"[bench] {what}: SIFT reconstruction for the reference points")
        rec = run_sfm(folder, options, work_dir=work / "work", log=lambda s: None).reconstruction
        ang = dict(zip(*(x.tolist() for x in point_triangulation_angles(rec))))
        rows = []
        for pid, p in rec.points3D.items():
            if len(p.track.elements) < min_track or ang[pid] < 10.0 or p.error > 1.0:
                continue
            for e in p.track.elements:
                im = rec.images[e.image_id]
                xy = im.points2D[e.point2D_idx].xy
                z = (im.cam_from_world() * p.xyz)[2]
                rows.append((im.name, xy[0], xy[1], z))
        names = np.array([r[0] for r in rows])
        arr = np.array([r[1:] for r in rows], np.float64).reshape(-1, 3)
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.savez(cache, names=names, uvz=arr)
    with np.load(cache) as f:
        names, uvz = f["names"], f["uvz"]
    return {n: tuple(uvz[names == n].T) for n in np.unique(names)}


def _dtu_reference_points(src: Path, work: Path, log) -> dict[str, tuple]:
    """Per view of DTU scan24: the reference points of a SIFT reconstruction of all 49 views (tracks >= 4)."""
    folder = work / "dtu_all" / "scene"
    if not (folder / "sparse" / "0").is_dir():
        _known_scene(folder, _dtu_views(src, range(49)), src)
    return _reference_points(folder, work / "dtu_all", SfmOptions(), 4, log, "DTU scan24, 49 views")


def heldout_absrel(points: dict, ref: dict, folds: int = HOLDOUT_FOLDS, radius: float = HOLDOUT_RADIUS_PX,
                   conditioning=None) -> tuple[float, int]:
    """AbsRel of the KNN-densified depth at reference points it did not see: per view and fold, every
    ``folds``-th reference point is held out, the view's points within ``radius`` px of a held-out one are
    removed, the rest densified (:func:`murre.depth.baseline.baseline_depth`) and read at the held-out pixels.
    ``points``: view name -> :class:`~murre.depth.sparse.ViewPoints`; ``ref``: view name -> (u, v, z)."""
    from scipy.spatial import cKDTree

    errs = []
    for name, vp in points.items():
        ru, rv, rz = (np.asarray(x, np.float64) for x in ref.get(name, (np.zeros(0),) * 3))
        for k in range(folds):
            ho = np.arange(k, len(rz), folds)
            if len(ho) == 0:
                continue
            keep = np.ones(len(vp), bool)
            if len(vp):
                d, _ = cKDTree(np.c_[ru[ho], rv[ho]]).query(np.c_[vp.u, vp.v])
                keep = d > radius
            D = baseline_depth(vp.subset(keep), vp.width, vp.height, conditioning=conditioning).depth
            iu = np.clip(ru[ho].astype(int), 0, vp.width - 1)
            iv = np.clip(rv[ho].astype(int), 0, vp.height - 1)
            dd = D[iv, iu]
            errs.append(np.where(dd > 0, np.abs(dd - rz[ho]) / rz[ho], np.nan))  # no depth: counted apart
    e = np.concatenate(errs) if errs else np.zeros(0)
    ok = np.isfinite(e)
    return (float(np.mean(e[ok])) if ok.any() else float("nan")), int(ok.sum())


def prepare_scene(name: str, data: Path, work: Path, log=print) -> BenchScene | None:
    """The scene folder (made once under ``work``) and its references; None when its data is absent."""
    import cv2


    folder = work / name / "scene"
    if name == "fountain":
        src = data / "fountain_small"
        if not src.is_dir():
            return None
        if not (folder / "sparse" / "0").is_dir():
            import_scene("log", src / "key.log", folder)
        depth = dict(zip(sorted(p.name for p in (src / "image").iterdir()), sorted((src / "depth").iterdir())))
        return BenchScene(name, folder, depth=lambda n: cv2.imread(str(depth[n]), cv2.IMREAD_UNCHANGED) / 1000.0,
                          mesh=src / "mesh.ply", voxel=0.01, thresholds=[0.02, 0.05],
                          note="33 views 640x480; AbsRel vs sensor depth, F vs mesh.ply (TSDF 1 cm)")
    if name == "redkitchen":
        src = data / "redkitchen"
        if not src.is_dir():
            return None
        if not (folder / "sparse" / "0").is_dir():
            import_scene("7scenes", src, folder)
        ref = sensor_reference(src, work / name / "reference" / "sensor_tsdf.ply")

        def depth(n):
            png = cv2.imread(str(src / n.replace(".color.jpg", ".depth.png")), cv2.IMREAD_UNCHANGED)
            return np.where((png == 0) | (png == 65535), 0.0, png / 1000.0)

        return BenchScene(name, folder, depth=depth, mesh=ref, voxel=0.02, thresholds=[0.05],
                          note="50 frames 640x480; AbsRel vs Kinect depth (unregistered), F vs TSDF of it (2 cm)")
    if name == "temple":
        src = data / "middlebury_temple_sparse"
        if not src.is_dir():
            return None
        if not (folder / "sparse" / "0").is_dir():
            import_scene("middlebury", src / "templeSR_par.txt", folder)
        lo, hi = np.array([-0.073568, 0.021728, -0.012445]), np.array([0.028855, 0.181892, 0.062736])
        ref = _reference_points(folder, work / name / "reference", SfmOptions(two_view_tracks=False,
                                min_triangulation_angle=1.5), 3, log, "temple, 16 views")
        return BenchScene(name, folder, box=(lo, hi), points=lambda n: ref.get(n, (np.zeros(0),) * 3), holdout=True,
                          note="16 views 640x480, no depth: AbsRel at held-out points seen by >= 3 views (and the "
                               "densified depths' agreement between neighbouring views)")
    if name in ("dtu3", "dtu10"):
        src = data / "dtu_scan24_monosdf"
        if not src.is_dir():
            return None
        _known_scene(folder, _dtu_views(src, (22, 25, 28) if name == "dtu3" else range(0, 49, 5)), src)
        ref = _dtu_reference_points(src, work, log)
        return BenchScene(name, folder, points=lambda n: ref.get(n, (np.zeros(0),) * 3), holdout=True,
                          note=("views 22/25/28" if name == "dtu3" else "views 0, 5, ..., 45") +
                          " 384x384; AbsRel at held-out points of a 49-view SIFT reconstruction")
    if name in ("synthetic", "synthetic3"):

        cfg = (SyntheticSceneConfig(seed=3, kind="object", num_views=8, write_known_cameras=True) if name == "synthetic"
               else SyntheticSceneConfig(seed=7, kind="object", num_views=3, arc_deg=105, width=384, height=384,
                                         write_known_cameras=True))
        syn = load_synthetic_scene(folder) if (folder / "sparse" / "0").is_dir() else generate_scene(folder, cfg)
        return BenchScene(name, folder, depth=syn.load_depth, mesh=syn.mesh_path, voxel=0.02, thresholds=[0.05],
                          note=f"{cfg.num_views} views {cfg.width}x{cfg.height}; exact depth and mesh")
    raise ValueError(f"unknown scene {name!r} (known: {', '.join(SCENES)})")


def _defaults() -> dict:
    o = SfmOptions()
    return {"min_triangulation_angle": o.min_triangulation_angle, "two_view_tracks": o.two_view_tracks,
            "dense.grid_step": o.dense.grid_step, "dense.num_neighbors": o.dense.num_neighbors}


def grid_steps(longest: int, cells=("auto", 80, 120, 160)) -> list[int]:
    """The ``dense.grid_step`` values of a sweep over grid cells along the longest side: ``"auto"`` is 0 (the
    automatic grid, coarse or fine by the points' precision), a number the explicit step, without repeats."""

    out = []
    for c in cells:
        step = 0 if c == "auto" else max(2, int(round(longest / c)))
        if step not in out:
            out.append(step)
    return out


def variants(matchers=("sift", "dense"), knobs=None, longest: int = 640) -> list[tuple[str, str, object, dict]]:
    """(matcher, knob, value, explicit options) of every run of the sweeps (``longest``: the images' longest
    side, for the grid steps); the default run of a matcher appears under every knob (it is measured once)."""
    base = _defaults()
    out = []
    for m in matchers:
        for knob, values in SWEEPS[m].items():
            if knobs and knob not in knobs:
                continue
            if knob == "dense.grid_step":
                values = grid_steps(longest, values)
            for v in values:
                opts = {"matcher": "auto" if m == "sift" else "dense", "min_triangulation_angle":
                        base["min_triangulation_angle"], "two_view_tracks": base["two_view_tracks"]}
                if m == "dense":
                    opts.update({k: base[k] for k in ("dense.grid_step", "dense.num_neighbors")})
                opts[knob] = v
                out.append((m, knob, v, opts))
    return out


def _override(k: str, v) -> str:
    return f"sfm.{k}={json.dumps(v)}"


def _abs_rel(pred: np.ndarray, ref: np.ndarray) -> tuple[float, int]:
    m = (ref > 0) & (pred > 0) & np.isfinite(pred)
    return (float(np.mean(np.abs(pred[m] - ref[m]) / ref[m])) if m.any() else float("nan")), int(m.sum())


def _resized(a: np.ndarray, shape) -> np.ndarray:
    import cv2

    if a.shape == tuple(shape):
        return a
    return cv2.resize(a.astype(np.float32), (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)


def _view_agreement(views, depths: dict, box) -> float:
    """Mean |z_ij - D_j| / D_j: view i's depth inside ``box`` (world) projected into its two nearest views j."""
    lo, hi = box
    C = np.array([v.center for v in views])
    errs = []
    for i, vi in enumerate(views):
        Di = depths[vi.name]
        H, W = Di.shape
        u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
        ok = Di > 0
        rays = np.stack([(u - vi.K[0, 2]) / vi.K[0, 0], (v - vi.K[1, 2]) / vi.K[1, 1], np.ones_like(u)], -1)[ok]
        Xc = rays * Di[ok][:, None]
        R, t = vi.cam_from_world[:, :3], vi.cam_from_world[:, 3]
        Xw = (Xc - t) @ R  # R^T (Xc - t)
        Xw = Xw[np.all((Xw >= lo) & (Xw <= hi), axis=1)]
        for j in np.argsort(np.linalg.norm(C - C[i], axis=1))[1:3]:
            vj = views[j]
            Dj = depths[vj.name]
            pc = Xw @ vj.cam_from_world[:, :3].T + vj.cam_from_world[:, 3]
            z = pc[:, 2]
            front = z > 0
            uj = np.floor(pc[front, 0] / z[front] * vj.K[0, 0] + vj.K[0, 2]).astype(int)
            vv = np.floor(pc[front, 1] / z[front] * vj.K[1, 1] + vj.K[1, 2]).astype(int)
            inside = (uj >= 0) & (uj < Dj.shape[1]) & (vv >= 0) & (vv < Dj.shape[0])
            dj = Dj[vv[inside], uj[inside]]
            zz = z[front][inside]
            has = dj > 0
            errs.append(np.abs(zz[has] - dj[has]) / dj[has])
    e = np.concatenate(errs) if errs else np.zeros(0)
    return float(np.mean(e)) if len(e) else float("nan")


def measure(scene: BenchScene, work_dir: Path, res) -> dict:
    """The metrics of a finished reconstruction in ``work_dir``."""

    sfm = load_sfm(work_dir)
    views = views_from_reconstruction(sfm.reconstruction)
    r = sfm.summary["reconstruction"]
    out = {"points": r["points"], "obs_per_view": r["mean_observations_per_image"], "track": r["mean_track_length"],
           "reproj_px": r["mean_reprojection_error"], "sfm_s_per_view": sfm.summary["seconds_per_view"],
           "views": len(views)}
    match = (sfm.summary["stages"].get("matching") or {}).get("stats") or {}
    if "grid_step" in match:  # the dense matcher's grid (the automatic one's probe: its precision)
        out["grid_step"] = match["grid_step"][0]
        if "grid_probe" in match:
            out["grid_probe_error"] = match["grid_probe"]["mean_angular_error"]
    depths, sparse_rel, absrel, n_px, empty, held = {}, [], [], 0, 0, {}
    for v in views:
        f = depth_files(work_dir, v.name).depth
        D = read_depth_file(f) if f.is_file() else np.zeros((v.height, v.width), np.float32)
        if not (D > 0).any():
            empty += 1
        depths[v.name] = D
        if scene.depth is not None:
            G = np.asarray(scene.depth(v.name), np.float64)
            a, n = _abs_rel(_resized(D, G.shape), G)
            absrel.append(a)
            n_px += n
            vp = load_view_points(sparse_path(work_dir, v.name))
            sd, sm = vp.rasterize()
            Gs = _resized(G, sd.shape)
            sm &= Gs > 0
            sparse_rel.append(np.abs(sd[sm] - Gs[sm]) / Gs[sm])
        elif scene.points is not None and scene.holdout:
            held[v.name] = load_view_points(sparse_path(work_dir, v.name))
        elif scene.points is not None:
            pu, pv, pz = scene.points(v.name)
            if len(pz) == 0:
                continue
            sx, sy = D.shape[1] / v.width, D.shape[0] / v.height
            iu = np.clip((np.asarray(pu) * sx).astype(int), 0, D.shape[1] - 1)
            iv = np.clip((np.asarray(pv) * sy).astype(int), 0, D.shape[0] - 1)
            d = D[iv, iu]
            ok = d > 0
            absrel.append(float(np.mean(np.abs(d[ok] - pz[ok]) / pz[ok])) if ok.any() else float("nan"))
            n_px += int(ok.sum())
    out["views_without_depth"] = empty
    if held:
        a, n = heldout_absrel(held, {name: scene.points(name) for name in held})
        absrel, n_px = [a], n
    if absrel:
        out["absrel"] = float(np.nanmean(absrel))
        out["absrel_pixels"] = n_px
    if sparse_rel:
        e = np.concatenate(sparse_rel)
        out["sparse_median_rel"] = float(np.median(e)) if len(e) else float("nan")
        out["sparse_over5"] = float(np.mean(e > 0.05)) if len(e) else float("nan")
    if scene.box is not None:
        out["agreement"] = _view_agreement(views, depths, scene.box)
    mesh = (res.metrics or {}).get("mesh") if res is not None else None
    if mesh:
        for thr, m in mesh.items():
            out[f"F@{thr}"] = m["fscore"]
            out[f"P@{thr}"] = m["precision"]
            out[f"R@{thr}"] = m["recall"]
    return out


def auto_rules(opts: dict) -> dict:
    """The rules behind the automatic values among ``opts`` (a changed rule is a new measurement)."""
    rules = {}
    if opts.get("min_triangulation_angle") == "auto":
        rules["angle"] = auto_angle_rule()
    if opts.get("matcher") == "dense" and opts.get("dense.grid_step") == 0:
        rules["grid"] = auto_grid_rule()
    return rules


def _fingerprint(scene: BenchScene, opts: dict) -> str:
    rules = auto_rules(opts)
    return fingerprint({"v": BENCH_VERSION, "scene": scene.name, "opts": opts, "voxel": scene.voxel,
                        "thresholds": scene.thresholds, **({"holdout": HOLDOUT_FOLDS} if scene.holdout else {}),
                        **({"rules": rules} if rules else {})})


def run_variant(scene: BenchScene, opts: dict, work: Path, log=print, rerun: bool = False) -> dict:
    """Reconstruct ``scene`` with the sfm options ``opts`` (explicit values) and the KNN baseline; metrics."""

    fp = _fingerprint(scene, opts)
    cache = work / scene.name / "results" / f"{fp}.json"
    if cache.is_file() and not rerun:
        return json.loads(cache.read_text())["metrics"]
    matching = {k: v for k, v in opts.items() if k not in TRIANGULATION_KNOBS}
    wd = work / scene.name / "runs" / fingerprint(matching)[:12]  # one SfM cache per matching setting
    ov = [f"work_dir={wd}", "progress=false", "report.enabled=false", "depth.source=baseline", "fusion.method=tsdf",
          *(_override(k, v) for k, v in opts.items())]
    if scene.voxel is not None:
        ov.append(f"fusion.tsdf.voxel_size={scene.voxel}")
    if scene.mesh is not None:
        ov += [f"evaluation.gt_mesh={scene.mesh}", f"evaluation.thresholds={json.dumps(scene.thresholds)}"]
    else:
        ov.append("evaluation.enabled=false")
    t0 = time.perf_counter()
    try:
        res = reconstruct(scene.folder, load_config(ov), log=lambda s: None)
        m = measure(scene, wd, res)
    except UsageError as e:  # e.g. too few points for any depth: the setting fails on this scene, a result too
        try:
            m = measure(scene, wd, None)
        except UsageError:
            m = {}
        m = {k: v for k, v in m.items() if k not in ("absrel", "agreement")}
        m["error"] = str(e).splitlines()[0].replace(str(work), "WORK")  # tables carry no machine paths
    m["run_s"] = time.perf_counter() - t0
    m["load"] = load_text()
    cache.parent.mkdir(parents=True, exist_ok=True)
    atomic_json(cache, {"scene": scene.name, "opts": opts, "metrics": m}, indent=1)
    log(f"  {scene.name} {json.dumps(opts)}: " + ", ".join(
        f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in m.items() if k != "load"))
    return m


def choice_rows(scene: BenchScene, runs: list[Run], defaults: dict) -> list[dict]:
    """Per (matcher, knob): the best value on this scene by F (1 % bound) and by AbsRel (2 % bound), the
    default's value and its loss against the best.  ``ok``: the default is within the bound of the scene's primary
    figure (F where a reference mesh exists, else the depth error); ``ok_both``: within both
    bounds.  A run that failed (``error``) counts as the worst value of every figure."""
    rows = []
    keys = sorted({(r.matcher, r.knob) for r in runs})
    for matcher, knob in keys:
        rs = [r for r in runs if (r.matcher, r.knob) == (matcher, knob)]
        dflt = [r for r in rs if r.value == defaults[knob]]
        if not dflt:
            continue
        d = dflt[0].metrics
        row = {"scene": scene.name, "matcher": matcher, "knob": knob, "default": defaults[knob], "ok": True}
        failed = [r.value for r in rs if "error" in r.metrics]  # a run that failed is the worst on every figure
        row["failed"] = failed
        fkey = f"F@{scene.thresholds[0]}" if scene.thresholds else None

        def f_of(r):
            return 0.0 if "error" in r.metrics else r.metrics[fkey]

        if fkey and all(fkey in r.metrics or "error" in r.metrics for r in rs):
            best = max(rs, key=f_of)
            loss = 1.0 - f_of(dflt[0]) / f_of(best) if f_of(best) > 0 else 0.0
            row.update(f_key=fkey, f_best=best.value, f_best_v=f_of(best), f_default=f_of(dflt[0]), f_loss=loss)
            row["f_ok"] = loss <= 0.01 + 1e-12
        ekeys = [k for k in ("absrel", "agreement") if any(k in r.metrics for r in rs)]
        ekey = ekeys[0] if ekeys else None

        def e_of(r):
            v = r.metrics.get(ekey, np.inf) if "error" not in r.metrics else np.inf
            return v if np.isfinite(v) else np.inf

        if ekey and any(np.isfinite(e_of(r)) for r in rs):
            best = min(rs, key=e_of)
            loss = e_of(dflt[0]) / e_of(best) - 1.0 if e_of(best) > 0 else 0.0
            row.update(e_key=ekey, e_best=best.value, e_best_v=e_of(best), e_default=e_of(dflt[0]), e_loss=loss)
            row["e_ok"] = loss <= 0.02 + 1e-12
        # the rule: F where the scene has a reference mesh, else the depth error; both are shown
        row["ok"] = row.get("f_ok", row.get("e_ok", True)) and "error" not in d
        row["ok_both"] = row.get("f_ok", True) and row.get("e_ok", True) and "error" not in d
        rows.append(row)
    return rows


def _fmt(v, nd=4) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, float):
        return "-" if not np.isfinite(v) else f"{v:.{nd}f}"
    return str(v)


def _value(v) -> str:
    """A knob's value as a table shows it."""
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def results_table(scenes: dict[str, BenchScene], runs: list[Run]) -> str:
    header = ["scene", "matcher", "knob = value", "points/view", "sparse med. err %", "AbsRel (or agreement)",
              "F (thr)", "P / R", "reproj. px", "grid px (probe: error / focal)", "SfM s/view", "run s"]
    rows = []
    seen = set()
    for r in runs:
        key = (r.scene, json.dumps(r.options, sort_keys=True), r.knob)
        if key in seen:
            continue
        seen.add(key)
        m, sc = r.metrics, scenes[r.scene]
        if "error" in m:
            rows.append([r.scene, r.matcher, f"{r.knob} = {_value(r.value)}", f"{m['obs_per_view']:.0f}"
                         if "obs_per_view" in m else "-", "-", f"failed: {m['error']}", "-", "-", "-", "-", "-",
                         f"{m.get('run_s', 0):.0f}"])
            continue
        f = ""
        pr = ""
        if sc.thresholds and f"F@{sc.thresholds[0]}" in m:
            f = " / ".join(f"{m[f'F@{t}']:.4f}" for t in sc.thresholds if f"F@{t}" in m) + \
                f" ({', '.join(f'{100 * t:g} cm' for t in sc.thresholds)})"
            t = sc.thresholds[0]
            pr = f"{m[f'P@{t}']:.3f} / {m[f'R@{t}']:.3f}"
        err = _fmt(m.get("absrel", m.get("agreement")))
        if "absrel" not in m and "agreement" in m:
            err += " (agreement)"
        grid = "-" if "grid_step" not in m else str(m["grid_step"]) + (
            f" ({m['grid_probe_error']:.2g})" if m.get("grid_probe_error") is not None else "")
        rows.append([r.scene, r.matcher, f"{r.knob} = {_value(r.value)}", f"{m['obs_per_view']:.0f}",
                     _fmt(100 * m["sparse_median_rel"], 2) if "sparse_median_rel" in m else "-", err, f or "-",
                     pr or "-", f"{m['reproj_px']:.3f}", grid, f"{m['sfm_s_per_view']:.2f}", f"{m.get('run_s', 0):.0f}"])
    return markdown_table(header, rows)


def choice_table(rows: list[dict]) -> str:
    header = ["scene", "matcher", "knob", "default", "F: best value (F)", "F: default (loss)",
              "AbsRel or agreement: best value", "... default (loss)", "failed", "within the bound (F, else AbsRel)",
              "within both"]
    out = []
    for r in rows:
        out.append([r["scene"], r["matcher"], r["knob"], _value(r["default"]),
                    f"{_value(r['f_best'])} ({r['f_best_v']:.4f})" if "f_best" in r else "-",
                    f"{r['f_default']:.4f} ({100 * r['f_loss']:+.2f} %)" if "f_best" in r else "-",
                    f"{_value(r['e_best'])} ({r['e_best_v']:.4f})" if "e_best" in r else "-",
                    f"{r['e_default']:.4f} ({100 * r['e_loss']:+.2f} %)" if "e_best" in r else "-",
                    ", ".join(_value(v) for v in r.get("failed", ())) or "-",
                    "yes" if r["ok"] else "**no**", "yes" if r.get("ok_both", r["ok"]) else "no"])
    return markdown_table(header, out)


def _longest_side(folder: Path) -> int:
    rec = read_model(folder / "sparse" / "0")
    return max(max(c.width, c.height) for c in rec.cameras.values())


def run_bench(scene_names, data: Path, work: Path, matchers=("sift", "dense"), knobs=None, log=print,
              rerun: bool = False) -> dict:
    """Measure every sweep on every scene (one scene at a time); returns the tables and the raw runs."""
    defaults = _defaults()
    cpu, load0 = f"{cpu_model()}, {simd_level()}, {os.cpu_count()} CPUs", load_text()
    scenes: dict[str, BenchScene] = {}
    runs: list[Run] = []
    choices: list[dict] = []
    for name in scene_names:
        sc = prepare_scene(name, data, work, log)
        if sc is None:
            log(f"skipping {name}: its data is not in {data}")
            continue
        scenes[name] = sc
        log(f"[bench] {name}: {sc.note}")
        sruns = []
        for m, knob, value, opts in variants(matchers, knobs, _longest_side(sc.folder)):
            sruns.append(Run(name, m, knob, value, opts, run_variant(sc, opts, work, log, rerun)))
        runs += sruns
        choices += choice_rows(sc, sruns, defaults)
    return {"cpu": cpu, "load_start": load0, "load_end": load_text(), "defaults": defaults,
            "scenes": {k: v.note for k, v in scenes.items()},
            "runs": [asdict(r) for r in runs], "results_table": results_table(scenes, runs),
            "choice_table": choice_table(choices), "all_within_bounds": all(c["ok"] for c in choices),
            "all_within_both": all(c["ok_both"] for c in choices)}
