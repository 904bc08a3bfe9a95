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

Depth is rendered by ray casting (Open3D ``RaycastingScene``) through the pixel centres; the z-depth of
the first hit (0 where nothing is hit).  The reference renders with pyrender, which culls back faces;
``cull_backfaces=True`` reproduces that (rays then pass through back-facing triangles).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from murre.evaluation.common import EvaluationError, Geometry, load_geometry, read_matrix
from murre.evaluation.metrics import nn_distances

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


def render_depth(scene_or_geom, K: np.ndarray, c2w: np.ndarray, width: int, height: int,
                 cull_backfaces: bool = False, geom: Geometry | None = None, max_passes: int = 8) -> np.ndarray:
    """(H, W) float32 z-depth of the first hit through each pixel centre (0 = no hit); K with integer
    pixel centres; c2w OpenCV axes."""
    import open3d as o3d

    scene = _scene(scene_or_geom) if isinstance(scene_or_geom, Geometry) else scene_or_geom
    K = np.asarray(K, np.float64)
    c2w = np.asarray(c2w, np.float64)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    dirs_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    dirs = dirs_c @ c2w[:3, :3].T  # camera z component 1 -> t_hit is the z-depth
    origin = np.broadcast_to(c2w[:3, 3], dirs.shape)
    rays = np.concatenate([origin, dirs], 1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy().astype(np.float64)
    if cull_backfaces:
        if geom is None and isinstance(scene_or_geom, Geometry):
            geom = scene_or_geom
        if geom is None:
            raise ValueError("cull_backfaces needs the geometry (pass geom=)")
        V, F = geom.vertices, geom.faces
        fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
        total = np.zeros_like(t)
        todo = np.arange(len(t))
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        for _ in range(max_passes):
            hit = np.isfinite(t[todo])
            back = np.zeros(len(todo), bool)
            back[hit] = np.einsum("ij,ij->i", fn[prim[todo][hit]], dirs[todo][hit]) > 0
            total[todo[~back]] += np.where(hit[~back], t[todo][~back], np.inf)
            todo_b = todo[back]
            if len(todo_b) == 0:
                todo = todo_b
                break
            # continue just behind the back face
            step = t[todo_b] * (1 + 1e-5) + 1e-6
            total[todo_b] += step
            o = origin[todo_b] + dirs[todo_b] * step[:, None]
            a2 = scene.cast_rays(o3d.core.Tensor(np.concatenate([o, dirs[todo_b]], 1).astype(np.float32)))
            t[todo_b] = a2["t_hit"].numpy()
            prim[todo_b] = a2["primitive_ids"].numpy().astype(np.int64)
            todo = todo_b
        total[todo] = np.inf
        t = total
    depth = np.where(np.isfinite(t), t, 0.0).reshape(height, width)
    return depth.astype(np.float32)


def refuse(geom: Geometry, frames: Sequence[np.ndarray], K: np.ndarray, width: int, height: int,
           voxel: float, sdf_trunc: float, depth_trunc: float, cull_backfaces: bool = False,
           block_resolution: int = 16) -> Geometry:
    """Render ``geom`` at every c2w of ``frames`` and TSDF-fuse the depth maps; returns the fused mesh.

    The references use Open3D's legacy ``ScalableTSDFVolume``, which integrates nothing in the Open3D
    build this project pins (0.20: every extraction is empty); the tensor ``VoxelBlockGrid`` implements
    the same volume (hashed blocks, truncated SDF averaged with unit weights, depth beyond ``depth_trunc``
    ignored, marching cubes over the observed voxels).
    """
    import open3d as o3d
    import open3d.core as o3c

    if not geom.is_mesh:
        raise EvaluationError("ScanNet re-fusion needs a triangle mesh (got a point cloud); set refuse=false")
    scene = _scene(geom)
    mult = float(sdf_trunc) / float(voxel)
    vbg = o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32),
                                        attr_channels=((1), (1)), voxel_size=float(voxel),
                                        block_resolution=int(block_resolution), block_count=1024,  # grows on demand
                                        device=o3c.Device("CPU:0"))
    Kt = o3c.Tensor(np.asarray(K, np.float64)[:3, :3].copy())
    for c2w in frames:
        d = render_depth(scene, K, c2w, width, height, cull_backfaces=cull_backfaces, geom=geom)
        d[d > depth_trunc] = 0.0
        if not (d > 0).any():
            continue
        img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d, np.float32)))
        ext = o3c.Tensor(np.linalg.inv(np.asarray(c2w, np.float64)))
        bc = vbg.compute_unique_block_coordinates(img, Kt, ext, 1.0, float(depth_trunc), mult)
        vbg.integrate(bc, img, Kt, ext, 1.0, float(depth_trunc), mult)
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
        s = float(sf.read_text().split()[0])
        o = np.array([float(t) for t in of.read_text().replace(",", " ").split()[:3]])
        return s, o
    if scale is None or offset is None:
        raise EvaluationError(f"{scene_dir}: no scale.txt/offset.txt and no scale/offset in the config")
    return float(scale), np.asarray(offset, np.float64)


def evaluate_scannet_scene(pred_path: Path | str, scene_dir: Path | str, gt_path: Path | str,
                           preset: str = "manhattan", mesh_space: str = "normalized", scale: float | None = None,
                           offset=None, do_refuse: bool = True, voxel: float | None = None,
                           depth_trunc: float | None = None, cull_backfaces: bool = False,
                           threshold: float = 0.05, down_sample: float = 0.02, frame_stride: int = 10,
                           monosdf_size: tuple[int, int] = (1296, 968), save_refused: Path | str | None = None) -> dict:
    """Score one scene with the ``manhattan`` or ``monosdf`` preset (see the module docstring).

    ``mesh_space``: ``normalized`` (the dataset's frame: Manhattan ``/scale + offset``, MonoSDF
    ``scale_mat_0``) or ``world`` (metres).
    """
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    if mesh_space not in ("normalized", "world"):
        raise ValueError(f"mesh_space must be 'normalized' or 'world', got {mesh_space!r}")
    P = PRESETS[preset]
    scene_dir = Path(scene_dir)
    geom = load_geometry(pred_path)
    vox = P["voxel"] if voxel is None else float(voxel)
    dtr = P["depth_trunc"] if depth_trunc is None else float(depth_trunc)
    info = {"preset": preset}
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
                          depth_trunc=dtr, cull_backfaces=cull_backfaces)
            info["num_frames"] = len(fr.c2w)
        geom = geom.transformed(to_world)
    else:
        from murre.evaluation.common import read_npz_cameras

        if mesh_space == "normalized":
            geom = geom.transformed(read_npz_cameras(scene_dir / "cameras.npz").scale_mat)
        if do_refuse:
            fr = load_monosdf_frames(scene_dir, stride=frame_stride, width=monosdf_size[0], height=monosdf_size[1])
            geom = refuse(geom, fr.c2w, fr.K, fr.width, fr.height, voxel=vox, sdf_trunc=P["trunc_factor"] * vox,
                          depth_trunc=dtr, cull_backfaces=cull_backfaces)
            info["num_frames"] = len(fr.c2w)
    if save_refused is not None:
        from murre.evaluation.common import save_geometry

        save_geometry(save_refused, geom)
    gt = load_geometry(gt_path)
    m = scannet_prf(geom.vertices, gt.vertices, threshold=threshold, down_sample=down_sample)
    m.update(info)
    return m
