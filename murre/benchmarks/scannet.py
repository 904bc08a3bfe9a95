"""ScanNet protocol: re-fusion at the test views, world transform, 2 cm vertex down-sampling, F@5cm.

``../shared/docs/eval_protocols.md`` section 5.  Two presets:

* ``manhattan`` (default; Murre's EVAL.md points to Manhattan-SDF): the mesh is in the normalised frame
  (world = normalised / scale + offset); depth is rendered at every ``images/*.png`` (640x480,
  ``intrinsic.txt``, normalised c2w ``pose/<id>.txt``) and TSDF-fused (:func:`refuse`;
  voxel 0.04*scale, trunc 3*voxel, depth_trunc 5.0 normalised units); the fused mesh goes to world;
  GT ``gt.obj`` (world).
* ``monosdf``: the mesh (normalised) goes to world with ``scale_mat_0``; depth rendered at 1296x968 with
  ``intrinsic/intrinsic_color.txt`` at every 10th ``pose/*.txt`` (world c2w); TSDF voxel 0.01 m, trunc
  0.03 m, depth_trunc 5 m; GT ``GTmesh_lowres/<scene>.obj``.

Then (both): the vertices of prediction and GT are voxel-down-sampled at 2 cm (voxel centroids, as
Open3D's ``voxel_down_sample``), NN distances both ways, accuracy / completeness / precision / recall
(strict ``<`` 5 cm) / F-score.

Depth is rendered by ray casting (Open3D ``RaycastingScene``) the way the references' renderer (pyrender,
OpenGL) rasterises: rays through the OpenGL pixel centres, near/far clipping planes 0.05 / 100 (pyrender's
defaults, in the units of the frame rendered in), back faces culled (``cull_backfaces=True``, the default:
rays pass through triangles whose normal points away from the camera).  Culling needs meshes whose
triangles face the cameras, as murre's TSDF meshes do (Open3D's marching cubes winds them towards the
observed free space); ``flip_faces=True`` reverses a mesh wound the other way round.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from murre.benchmarks.base import SceneSpec, fill_template, geometry_file
from murre.benchmarks.paper import scannet_scenes
from murre.evaluation.common import EvaluationError, Geometry, load_geometry, merge_duplicate_vertices, read_matrix, read_npz_cameras, save_geometry
from murre.evaluation.metrics import nn_distances
from murre.scene import KnownView, invert_pose, opencv_to_colmap_K
from murre.scene.importers import import_monosdf

__all__ = ["voxel_downsample", "render_depth", "refuse", "scannet_prf", "ManhattanFrames", "load_manhattan_frames",
           "load_monosdf_frames", "evaluate_scannet_scene", "PRESETS"]

PRESETS = {
    # voxel/trunc in the frame the fusion runs in; for manhattan that is the normalised frame, so they are
    # multiplied by the scene's scale (voxel 0.04 m * scale); depth_trunc 5.0 normalised units.
    "manhattan": {"voxel": 0.04, "trunc_factor": 3.0, "depth_trunc": 5.0, "scale_voxel": True},
    "monosdf": {"voxel": 0.01, "trunc_factor": 3.0, "depth_trunc": 5.0, "scale_voxel": False},
}


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Centroid of the points in each voxel, the voxels being those of Open3D's ``voxel_down_sample``
    (origin at min(points) - voxel/2); output sorted by voxel index, so it is deterministic."""
    P = np.asarray(points, np.float64).reshape(-1, 3)
    if len(P) == 0 or voxel <= 0:
        return P.copy()
    origin = P.min(0) - 0.5 * voxel
    idx = np.floor((P - origin) / voxel).astype(np.int64)
    _, inv = np.unique(idx, axis=0, return_inverse=True)
    inv = inv.ravel()
    n = inv.max() + 1
    cnt = np.bincount(inv, minlength=n).astype(np.float64)
    out = np.stack([np.bincount(inv, weights=P[:, k], minlength=n) for k in range(3)], 1)
    return out / cnt[:, None]


def _scene(geom: Geometry):
    import open3d as o3d

    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(np.asarray(geom.vertices, np.float32))
    mesh.triangle.indices = o3d.core.Tensor(np.asarray(geom.faces, np.int32))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    return scene


def _face_normals(geom: Geometry) -> np.ndarray:
    V, F = np.asarray(geom.vertices, np.float64), np.asarray(geom.faces, np.int64)
    return np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])


def render_depth(scene_or_geom, K: np.ndarray, c2w: np.ndarray, width: int, height: int,
                 cull_backfaces: bool = False, geom: Geometry | None = None, max_passes: int = 64,
                 pixel_offset: float = 0.0, znear: float = 0.0, zfar: float = np.inf,
                 stats: dict | None = None, face_normals: np.ndarray | None = None) -> np.ndarray:
    """(H, W) float32 z-depth of the first hit through each pixel (0 = no hit); c2w OpenCV axes.

    The ray of pixel (u, v) goes through ``(u + pixel_offset, v + pixel_offset)`` in K's coordinates:
    0 for K with integer pixel centres; 0.5 is what an OpenGL renderer (pyrender) samples, its window
    coordinate of pixel u being ``fx x / z + cx = u + 0.5``.  Hits nearer than ``znear`` are clipped
    (the ray goes on behind them) and hits beyond ``zfar`` give no depth, as OpenGL's clipping planes.
    ``cull_backfaces``: triangles whose normal (right-hand rule over the vertex order) points away from the
    camera are invisible, as with OpenGL's default culling (front = counter-clockwise on screen).
    ``stats`` (optional dict) accumulates ``rays_hit`` (rays whose first hit is in range) and
    ``backface_first_hits`` (of those, the ones whose first hit is a back face).  ``face_normals``: the
    geometry's (unnormalised) face normals, when the caller renders it many times.
    """
    import open3d as o3d

    if geom is None and isinstance(scene_or_geom, Geometry):
        geom = scene_or_geom
    scene = _scene(scene_or_geom) if isinstance(scene_or_geom, Geometry) else scene_or_geom
    K = np.asarray(K, np.float64)
    c2w = np.asarray(c2w, np.float64)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64) + pixel_offset,
                       np.arange(height, dtype=np.float64) + pixel_offset)
    dirs_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    dirs = dirs_c @ c2w[:3, :3].T  # camera z component 1 -> t is the z-depth
    origin = np.broadcast_to(c2w[:3, 3], dirs.shape)
    fn = face_normals
    if fn is None and geom is not None and (cull_backfaces or stats is not None):
        fn = _face_normals(geom)
    if cull_backfaces and fn is None:
        raise ValueError("cull_backfaces needs the geometry (pass geom=)")

    def cast(idx: np.ndarray, start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        o = origin[idx] + dirs[idx] * start[:, None]
        a = scene.cast_rays(o3d.core.Tensor(np.concatenate([o, dirs[idx]], 1).astype(np.float32)))
        return a["t_hit"].numpy().astype(np.float64), a["primitive_ids"].numpy().astype(np.int64)

    n = len(dirs)
    start = np.full(n, float(znear))  # where each ray (re)starts, in z-depth along it
    depth = np.full(n, np.inf)
    todo = np.arange(n)
    first = True
    for _ in range(max_passes if cull_backfaces else 1):
        t, prim = cast(todo, start[todo])
        hit = np.isfinite(t)
        back = np.zeros(len(todo), bool)
        if fn is not None:
            back[hit] = np.einsum("ij,ij->i", fn[prim[hit]], dirs[todo][hit]) > 0
        if first and stats is not None:
            in_range = hit & (start[todo] + t <= zfar)
            stats["rays_hit"] = stats.get("rays_hit", 0) + int(in_range.sum())
            stats["backface_first_hits"] = stats.get("backface_first_hits", 0) + int((in_range & back).sum())
            first = False
        if not cull_backfaces:
            back[:] = False
        done = hit & ~back
        depth[todo[done]] = start[todo[done]] + t[done]
        # go on just behind a back face (relative + absolute step, so the same triangle is not hit again)
        nxt = todo[back]
        start[nxt] = start[nxt] + t[back] * (1 + 1e-5) + 1e-6
        todo = nxt
        if len(todo) == 0:
            break
    depth[depth > zfar] = np.inf
    return np.where(np.isfinite(depth), depth, 0.0).reshape(height, width).astype(np.float32)


def refuse(geom: Geometry, frames: Sequence[np.ndarray], K: np.ndarray, width: int, height: int,
           voxel: float, sdf_trunc: float, depth_trunc: float, cull_backfaces: bool = True,
           znear: float = 0.05, zfar: float = 100.0, block_resolution: int = 16,
           stats: dict | None = None) -> Geometry:
    """Render ``geom`` at every c2w of ``frames`` and TSDF-fuse the depth maps; returns the fused mesh.

    As the references: depth rendered the way pyrender renders it (rays through the pixel centres of an
    OpenGL window, ``u + 0.5``; clipping planes ``znear``/``zfar``, pyrender's defaults 0.05 / 100 in the
    frame's units; back faces culled unless ``cull_backfaces=False``), fused into a TSDF volume that takes
    a voxel's depth from the pixel nearest to its projection (the legacy volume's ``int(u + 0.5)``).
    The references use Open3D's legacy ``ScalableTSDFVolume``, which integrates nothing in the Open3D
    build this project pins (0.20: every extraction is empty); the tensor ``VoxelBlockGrid`` implements
    the same volume (hashed blocks, truncated SDF averaged with unit weights, depth beyond ``depth_trunc``
    ignored, marching cubes over the observed voxels).  It samples pixel ``floor(u)``, so it is given K
    with the principal point moved by half a pixel: ``floor(u + 0.5)``, the legacy rounding.
    ``stats`` (optional dict) receives ``frames_integrated`` and the counts of :func:`render_depth`.
    """
    import open3d as o3d
    import open3d.core as o3c

    if not geom.is_mesh:
        raise EvaluationError("ScanNet re-fusion needs a triangle mesh (got a point cloud); set refuse=false")
    stats = {} if stats is None else stats
    scene = _scene(geom)
    mult = float(sdf_trunc) / float(voxel)
    vbg = o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32),
                                        attr_channels=((1), (1)), voxel_size=float(voxel),
                                        block_resolution=int(block_resolution), block_count=1024,  # grows on demand
                                        device=o3c.Device("CPU:0"))
    K = np.asarray(K, np.float64)[:3, :3]
    K_round = K.copy()
    K_round[0, 2] += 0.5
    K_round[1, 2] += 0.5
    Kt = o3c.Tensor(K_round)
    stats["frames_integrated"] = 0
    fn = _face_normals(geom)
    for c2w in frames:
        d = render_depth(scene, K, c2w, width, height, cull_backfaces=cull_backfaces, geom=geom, pixel_offset=0.5,
                         znear=znear, zfar=zfar, stats=stats, face_normals=fn)
        d[d > depth_trunc] = 0.0
        if not (d > 0).any():
            continue
        img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d, np.float32)))
        ext = o3c.Tensor(np.linalg.inv(np.asarray(c2w, np.float64)))
        bc = vbg.compute_unique_block_coordinates(img, Kt, ext, 1.0, float(depth_trunc), mult)
        vbg.integrate(bc, img, Kt, ext, 1.0, float(depth_trunc), mult)
        stats["frames_integrated"] += 1
    if vbg.hashmap().size() == 0:
        return Geometry(np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    m = vbg.extract_triangle_mesh(weight_threshold=0.5)  # observed voxels (unit weights)
    V = m.vertex.positions.numpy().astype(np.float64).reshape(-1, 3)
    F = m.triangle.indices.numpy().astype(np.int64).reshape(-1, 3) if len(V) else np.zeros((0, 3), np.int64)
    return Geometry(V.copy(), F.copy())


def scannet_prf(pred_vertices: np.ndarray, gt_vertices: np.ndarray, threshold: float = 0.05,
                down_sample: float | None = 0.02) -> dict:
    """The Manhattan-SDF evaluator on vertices (world, metres)."""
    p = np.asarray(pred_vertices, np.float64)
    g = np.asarray(gt_vertices, np.float64)
    if down_sample:
        p, g = voxel_downsample(p, down_sample), voxel_downsample(g, down_sample)
    d_pg = nn_distances(p, g)  # precision / accuracy
    d_gp = nn_distances(g, p)  # recall / completeness
    prec = float(np.mean(d_pg < threshold)) if len(d_pg) else 0.0
    rec = float(np.mean(d_gp < threshold)) if len(d_gp) else 0.0
    f = 2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0
    acc = float(np.mean(d_pg)) if len(d_pg) else float("inf")
    comp = float(np.mean(d_gp)) if len(d_gp) else float("inf")
    return {"accuracy": acc, "completeness": comp, "chamfer": 0.5 * (acc + comp), "precision": prec,
            "recall": rec, "fscore": float(f), "threshold": threshold, "num_pred": int(len(p)), "num_gt": int(len(g))}


@dataclass
class ManhattanFrames:
    K: np.ndarray  # 3x3, integer pixel centres
    width: int
    height: int
    c2w: list[np.ndarray]  # in the frame the poses are stored in
    names: list[str]


def _image_size(path: Path) -> tuple[int, int]:
    from PIL import Image

    with Image.open(path) as im:
        return im.size


def _int_key(p: Path):
    try:
        return (0, int(p.stem))
    except ValueError:
        return (1, p.stem)


def load_manhattan_frames(scene_dir: Path | str) -> ManhattanFrames:
    """``images/<id>.png`` + ``pose/<id>.txt`` (normalised c2w) + ``intrinsic.txt`` (4x4)."""
    scene_dir = Path(scene_dir)
    img_dir = scene_dir / "images"
    if not img_dir.is_dir():
        raise EvaluationError(f"{img_dir}: folder does not exist")
    imgs = sorted((p for p in img_dir.iterdir() if p.suffix.lower() in (".png", ".jpg")), key=_int_key)
    if not imgs:
        raise EvaluationError(f"{img_dir}: no images")
    K = read_matrix(scene_dir / "intrinsic.txt", (4, 4), "intrinsics")[:3, :3]
    w, h = _image_size(imgs[0])
    poses, names = [], []
    for p in imgs:
        T = read_matrix(scene_dir / "pose" / f"{p.stem}.txt", (4, 4), "pose")
        if np.all(np.isfinite(T)):
            poses.append(T)
            names.append(p.name)
    return ManhattanFrames(K=K, width=w, height=h, c2w=poses, names=names)


def load_monosdf_frames(scan_dir: Path | str, stride: int = 10, width: int = 1296, height: int = 968) -> ManhattanFrames:
    """MonoSDF eval inputs: ``pose/*.txt`` (world c2w, all frames; every ``stride``-th after a numeric
    sort, keeping the ones with any finite entry, as the reference) and ``intrinsic/intrinsic_color.txt``."""
    scan_dir = Path(scan_dir)
    pdir = scan_dir / "pose"
    if not pdir.is_dir():
        raise EvaluationError(f"{pdir}: folder does not exist")
    files = sorted((p for p in pdir.iterdir() if p.suffix == ".txt"), key=_int_key)[::stride]
    K = read_matrix(scan_dir / "intrinsic" / "intrinsic_color.txt", (4, 4), "intrinsics")[:3, :3]
    poses, names = [], []
    for p in files:
        T = read_matrix(p, (4, 4), "pose") if "inf" not in p.read_text().lower() else np.full((4, 4), np.inf)
        if np.isfinite(T).any() and np.all(np.isfinite(T)):
            poses.append(T)
            names.append(p.stem)
    return ManhattanFrames(K=K, width=width, height=height, c2w=poses, names=names)


def _read_scale_offset(scene_dir: Path, scale, offset) -> tuple[float, np.ndarray]:
    sf, of = scene_dir / "scale.txt", scene_dir / "offset.txt"
    if sf.is_file() and of.is_file():
        s = read_matrix(sf, (1, 1), "scale")[0, 0]
        o = read_matrix(of, (1, 3), "offset")[0]
        if not s > 0:
            raise EvaluationError(f"{sf}: scale must be positive, got {s:g}")
        return float(s), o
    if scale is None or offset is None:
        raise EvaluationError(f"{scene_dir}: no scale.txt/offset.txt and no scale/offset in the config")
    return float(scale), np.asarray(offset, np.float64)


BACKFACE_WARNING = 0.5  # warn when more than this fraction of the rendered rays first hit a back face


def evaluate_scannet_scene(pred_path: Path | str, scene_dir: Path | str, gt_path: Path | str,
                           preset: str = "manhattan", mesh_space: str = "normalized", scale: float | None = None,
                           offset=None, do_refuse: bool = True, voxel: float | None = None,
                           depth_trunc: float | None = None, cull_backfaces: bool = True, flip_faces: bool = False,
                           znear: float = 0.05, zfar: float = 100.0,
                           threshold: float = 0.05, down_sample: float = 0.02, frame_stride: int = 10,
                           monosdf_size: tuple[int, int] = (1296, 968), save_refused: Path | str | None = None) -> dict:
    """Score one scene with the ``manhattan`` or ``monosdf`` preset (see the module docstring).

    ``mesh_space``: ``normalized`` (the dataset's frame: Manhattan ``/scale + offset``, MonoSDF
    ``scale_mat_0``) or ``world`` (metres).  ``cull_backfaces`` (the reference renderer's behaviour) needs
    triangles that face the cameras; ``flip_faces`` reverses the winding of a mesh made the other way
    round.  The result's ``backface_first_hit_fraction`` tells which way a mesh faces (a warning is added
    when most rays first meet a back face).  Meshes are read as the references read them: the prediction
    through ``trimesh.load`` (duplicate vertices merged; it matters only with ``do_refuse=False``), the
    GT with Open3D (``manhattan``) or ``trimesh.load`` (``monosdf``, which also re-reads the re-fused mesh
    with ``trimesh.load``).
    """
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    if mesh_space not in ("normalized", "world"):
        raise ValueError(f"mesh_space must be 'normalized' or 'world', got {mesh_space!r}")
    P = PRESETS[preset]
    scene_dir = Path(scene_dir)
    geom = load_geometry(pred_path, merge_vertices=True, what="reconstruction")
    if flip_faces and geom.is_mesh:
        geom = Geometry(geom.vertices, geom.faces[:, [0, 2, 1]].copy())
    vox = P["voxel"] if voxel is None else float(voxel)
    dtr = P["depth_trunc"] if depth_trunc is None else float(depth_trunc)
    info: dict = {"preset": preset, "warnings": []}
    stats: dict = {}
    render = dict(cull_backfaces=cull_backfaces, znear=znear, zfar=zfar, stats=stats)
    if preset == "manhattan":
        s, o = _read_scale_offset(scene_dir, scale, offset)
        to_world = np.eye(4)
        to_world[:3, :3] /= s
        to_world[:3, 3] = o
        if mesh_space == "world":  # fusion runs in the normalised frame, as the reference
            geom = geom.transformed(np.linalg.inv(to_world))
        if do_refuse:
            fr = load_manhattan_frames(scene_dir)
            geom = refuse(geom, fr.c2w, fr.K, fr.width, fr.height, voxel=vox * s, sdf_trunc=P["trunc_factor"] * vox * s,
                          depth_trunc=dtr, **render)
            info["num_frames"] = len(fr.c2w)
        geom = geom.transformed(to_world)
    else:
        if mesh_space == "normalized":
            geom = geom.transformed(read_npz_cameras(scene_dir / "cameras.npz").scale_mat)
        if do_refuse:
            fr = load_monosdf_frames(scene_dir, stride=frame_stride, width=monosdf_size[0], height=monosdf_size[1])
            geom = refuse(geom, fr.c2w, fr.K, fr.width, fr.height, voxel=vox, sdf_trunc=P["trunc_factor"] * vox,
                          depth_trunc=dtr, **render)
            geom = merge_duplicate_vertices(geom)  # the reference writes it and reads it back with trimesh.load
            info["num_frames"] = len(fr.c2w)
    if do_refuse:
        hits = stats.get("rays_hit", 0)
        frac = stats.get("backface_first_hits", 0) / hits if hits else float("nan")
        info["backface_first_hit_fraction"] = frac
        if hits and frac > BACKFACE_WARNING:
            how = "culled, as by the reference renderer" if cull_backfaces else "rendered anyway"
            info["warnings"].append(
                f"{100 * frac:.0f} % of the rendered rays first hit a back face ({how}): the mesh's triangles seem "
                f"to face away from the cameras; if its winding is inverted, set benchmark.protocol.flip_faces=true")
        if not geom.is_mesh or len(geom.vertices) == 0:
            info["warnings"].append("the re-fused mesh is empty (nothing was rendered at the test views)")
    if save_refused is not None:
        save_geometry(save_refused, geom)
    gt = load_geometry(gt_path, merge_vertices=preset == "monosdf", what="ground-truth mesh")
    m = scannet_prf(geom.vertices, gt.vertices, threshold=threshold, down_sample=down_sample)
    m.update(info)
    return m


# ----------------------------------------------------------------------------------------------------
# the driver's hooks: scenes, scoring, known views (murre.benchmarks.harness)


def specs(cfg: dict, keys: list) -> list[SceneSpec]:
    """The ScanNet scenes named by ``keys`` (the config's scene list)."""
    table = scannet_scenes()
    root = Path(cfg["data_root"])
    preset = cfg["benchmark"]["protocol"]["preset"]
    out = []
    for k in keys:
        k = str(k)
        if k.startswith("scene"):
            k = k[len("scene"):]
        if k not in table:
            raise EvaluationError(f"ScanNet scene {k!r}: not in data/benchmarks/scannet_scenes.csv ({sorted(table)})")
        r = table[k]
        d = root / (k if preset == "manhattan" else r["monosdf_scan"])
        out.append(SceneSpec(k, k, d, dict(r)))
    return out


def score(cfg: dict, spec: SceneSpec, pred: Path, ctx: dict) -> dict:
    """Score one ScanNet scene's prediction with the protocol in ``cfg.benchmark.protocol``."""
    p = cfg["benchmark"]["protocol"]
    gt_tpl = cfg["benchmark"]["gt"][p["preset"]]
    gt = fill_template(gt_tpl, data_root=cfg["data_root"], gt_root=cfg["gt_root"] or cfg["data_root"],
                       scene_dir=str(spec.data_dir), scene=spec.key)
    return evaluate_scannet_scene(geometry_file(cfg, pred), spec.data_dir, gt, preset=p["preset"],
                                  mesh_space=p["mesh_space"], scale=spec.extra.get("scale"),
                                  offset=spec.extra.get("offset"), do_refuse=p["refuse"], voxel=p["voxel"],
                                  depth_trunc=p["depth_trunc"], cull_backfaces=p["cull_backfaces"],
                                  flip_faces=p["flip_faces"], znear=p["znear"],
                                  zfar=p["zfar"], threshold=p["threshold"], down_sample=p["down_sample"],
                                  frame_stride=p["monosdf_frame_stride"], monosdf_size=tuple(p["monosdf_size"]))


def views(cfg: dict, spec: SceneSpec):
    """(known views, image folder) of one ScanNet scene, for ``run=true`` (``benchmark.prepare``)."""
    pp = cfg["benchmark"]["prepare"]
    stride = int(pp["view_stride"])
    p = cfg["benchmark"]["protocol"]
    if p["preset"] == "monosdf":
        views = import_monosdf(spec.data_dir / "cameras.npz", image_dir=spec.data_dir,
                               normalize=p["mesh_space"] == "normalized")
        return views[::stride], spec.data_dir
    fr = load_manhattan_frames(spec.data_dir)
    K = opencv_to_colmap_K(fr.K)
    if p["mesh_space"] == "world":
        s, o = _read_scale_offset(spec.data_dir, spec.extra.get("scale"), spec.extra.get("offset"))
        poses = []
        for T in fr.c2w:
            T = T.copy()
            T[:3, 3] = T[:3, 3] / s + o
            poses.append(T)
    else:
        poses = fr.c2w
    views = [KnownView(n, fr.width, fr.height, K, invert_pose(T)) for n, T in zip(fr.names, poses)]
    return views[::stride], spec.data_dir / "images"
