"""Replica protocol: frustum culling with the trajectory, GT-OBB crop, seeded surface sampling, F@5cm.

``../shared/docs/eval_protocols.md`` section 4 (MonoSDF ``replica_eval``, from NICE-SLAM):

1. :func:`cull_frustum` -- a vertex is visible if some trajectory pose sees it (z > 0, 0 < u < W,
   0 < v < H with the fixed 1200x680, f=600 camera); faces with no visible vertex are dropped.
2. :func:`obb_crop` -- both meshes are expressed in the frame of the GT's oriented bounding box
   (``trimesh.bounds.oriented_bounds``, as the reference); the reconstruction keeps the vertices strictly
   inside the GT's box enlarged 5 % about its centre (and the faces with all three vertices inside).
3. 200,000 area-weighted random samples per surface (seeded), NN distances both ways, accuracy,
   completion, precision/recall (strict ``<`` 5 cm) and F-score.

Data layout (MonoSDF)::

    DATA/scan{k}/cameras.npz      world_mat_i, scale_mat_i (K for the 1200x680 originals)
    DATA/scan{k}/traj.txt         c2w 4x4 per line (16 numbers), metres, OpenCV axes
    DATA/scan{k}/*_rgb.png        384x384 crops (the images run=true feeds murre by default)
    DATA/cull_GTmesh/{room0..office4}.ply   pre-culled GT meshes (world frame of traj.txt)
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from murre.benchmarks.base import SceneSpec, fill_template, geometry_file
from murre.benchmarks.paper import replica_scenes
from murre.evaluation.common import EvaluationError, Geometry, filter_faces, load_geometry, read_npz_cameras, read_traj
from murre.evaluation.metrics import mesh_metrics, sample_mesh_points
from murre.scene import KnownView, invert_pose, opencv_to_colmap_K
from murre.scene.importers import import_monosdf

__all__ = ["REPLICA_CAMERA", "OBB_METHODS", "cull_frustum", "oriented_box", "obb_crop", "replica_metrics",
           "evaluate_replica_scene", "normal_consistency"]

#: NICE-SLAM Replica camera: W, H, fx, fy, cx, cy (integer pixel centres).
REPLICA_CAMERA = (1200, 680, 600.0, 600.0, 599.5, 339.5)


def visible_vertices(V: np.ndarray, c2w: np.ndarray, camera=REPLICA_CAMERA, chunk: int = 64) -> np.ndarray:
    """Boolean per vertex: seen by at least one pose (no occlusion test)."""
    W, H, fx, fy, cx, cy = camera
    V = np.asarray(V, np.float64)
    seen = np.zeros(len(V), bool)
    c2w = np.asarray(c2w, np.float64).reshape(-1, 4, 4)
    for T in c2w:
        if not np.all(np.isfinite(T)):
            continue
        R, t = T[:3, :3], T[:3, 3]
        Xc = (V - t) @ R  # world -> camera: R^T (X - t)
        z = Xc[:, 2]
        ok = z > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            u = fx * Xc[:, 0] / z + cx
            v = fy * Xc[:, 1] / z + cy
        seen |= ok & (u > 0) & (u < W) & (v > 0) & (v < H)
    return seen


def cull_frustum(geom: Geometry, c2w: np.ndarray, camera=REPLICA_CAMERA) -> Geometry:
    """Drop faces whose three vertices are all invisible (vertices kept); points: drop invisible points."""
    seen = visible_vertices(geom.vertices, c2w, camera)
    if geom.is_mesh:
        return Geometry(geom.vertices, filter_faces(geom.faces, seen, "any"))
    return Geometry(geom.vertices[seen], None)


OBB_METHODS = ("trimesh", "minimal_approx", "pca", "aabb")


def oriented_box(points: np.ndarray, method: str = "trimesh") -> np.ndarray:
    """4x4 transform moving ``points`` into the frame of their oriented bounding box (centred at 0).

    ``method``: ``trimesh`` (``trimesh.bounds.oriented_bounds``, the reference's box), or, as departures,
    ``minimal_approx`` (Open3D's hull-face approximation), ``pca`` (Open3D) or ``aabb`` (axis-aligned).
    A box with a non-finite transform or without volume is an error (it would crop about the origin).
    """
    P = np.asarray(points, np.float64).reshape(-1, 3)
    if method not in OBB_METHODS:
        raise EvaluationError(f"obb_method must be one of {list(OBB_METHODS)}, got {method!r}")
    if len(P) < 4:
        raise EvaluationError(f"oriented bounding box ({method}): {len(P)} ground-truth vertices, at least 4 needed")
    if method == "trimesh":
        import trimesh

        T, _ = trimesh.bounds.oriented_bounds(P)
        T = np.asarray(T, np.float64)
    elif method == "aabb":
        T = np.eye(4)
        T[:3, 3] = -0.5 * (P.min(0) + P.max(0))
    else:
        import open3d as o3d

        m = {"minimal_approx": o3d.t.geometry.MethodOBBCreate.MINIMAL_APPROX,
             "pca": o3d.t.geometry.MethodOBBCreate.PCA}[method]
        box = o3d.t.geometry.OrientedBoundingBox.create_from_points(o3d.core.Tensor(P), robust=False, method=m)
        R = box.rotation.numpy().astype(np.float64)
        c = box.center.numpy().astype(np.float64)
        T = np.eye(4)
        T[:3, :3] = R.T
        T[:3, 3] = -R.T @ c
    g = P @ T[:3, :3].T + T[:3, 3]
    ext = g.max(0) - g.min(0)
    if not (np.all(np.isfinite(T)) and np.all(ext > 0)):
        raise EvaluationError(f"oriented bounding box ({method}) of the ground truth is empty or not finite "
                              f"(extent {ext.tolist()})")
    return T


def obb_crop(rec: Geometry, gt_vertices: np.ndarray, enlarge: float = 1.05, method: str = "trimesh") -> Geometry:
    """Keep the reconstruction inside the GT's oriented box enlarged by ``enlarge`` about its centre."""
    T = oriented_box(gt_vertices, method)
    g = gt_vertices @ T[:3, :3].T + T[:3, 3]
    lo, hi = g.min(0) * enlarge, g.max(0) * enlarge
    r = rec.vertices @ T[:3, :3].T + T[:3, 3]
    inside = np.all((r > lo) & (r < hi), axis=1)
    if rec.is_mesh:
        return Geometry(rec.vertices, filter_faces(rec.faces, inside, "all"))
    return Geometry(rec.vertices[inside], None)


def _sample(geom: Geometry, n: int, seed: int) -> np.ndarray:
    if geom.is_mesh:
        return sample_mesh_points((geom.vertices, geom.faces), n, seed=seed)
    P = geom.vertices
    if len(P) <= n:
        return P.copy()
    return P[np.random.default_rng(seed).choice(len(P), n, replace=False)]


def _sample_with_normals(geom: Geometry, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    V, F = geom.vertices, geom.faces
    rng = np.random.default_rng(seed)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    cr = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cr, axis=1)
    tri = rng.choice(len(F), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    pts = (1 - s)[:, None] * a[tri] + (s * (1 - r2))[:, None] * b[tri] + (s * r2)[:, None] * c[tri]
    nrm = cr[tri] / np.maximum(np.linalg.norm(cr[tri], axis=1, keepdims=True), 1e-12)
    return pts, nrm


def normal_consistency(rec: Geometry, gt: Geometry, n: int, seed: int) -> dict:
    """|n . n_NN| both ways with the face normals of area-weighted samples (not reported by Murre)."""
    from scipy.spatial import cKDTree

    if not (rec.is_mesh and gt.is_mesh):
        return {}
    pr, nr = _sample_with_normals(rec, n, seed + 2)
    pg, ng = _sample_with_normals(gt, n, seed + 3)
    _, i_rg = cKDTree(pg).query(pr, workers=-1)
    _, i_gr = cKDTree(pr).query(pg, workers=-1)
    na = float(np.mean(np.abs(np.sum(nr * ng[i_rg], 1))))
    nc = float(np.mean(np.abs(np.sum(ng * nr[i_gr], 1))))
    return {"normal_acc": na, "normal_comp": nc, "normal_avg": 0.5 * (na + nc)}


def replica_metrics(rec: Geometry, gt: Geometry, n_samples: int = 200_000, threshold: float = 0.05,
                    obb_enlarge: float = 1.05, obb_method: str = "trimesh", seed: int = 0,
                    normals: bool = False) -> dict:
    """Metrics of a world-frame, already frustum-culled reconstruction against the culled GT mesh."""
    if obb_enlarge is not None and obb_enlarge > 0:
        rec = obb_crop(rec, gt.vertices, obb_enlarge, obb_method)
    if rec.is_mesh and len(rec.faces) == 0 or len(rec.vertices) == 0:
        raise EvaluationError("nothing of the reconstruction is left after culling and cropping")
    pr = _sample(rec, n_samples, seed)
    pg = _sample(gt, n_samples, seed + 1)
    m = mesh_metrics(pr, pg, threshold)
    m = {"accuracy": m["accuracy"], "completion": m["completeness"], "chamfer": m["chamfer"],
         "precision": m["precision"], "recall": m["recall"], "fscore": m["fscore"], "threshold": threshold,
         "num_pred": m["num_pred"], "num_gt": m["num_gt"]}
    if normals:
        m.update(normal_consistency(rec, gt, n_samples, seed))
    return m


def evaluate_replica_scene(pred_path: Path | str, scan_dir: Path | str, gt_path: Path | str,
                           mesh_space: str = "world", camera=REPLICA_CAMERA, cull: bool = True,
                           n_samples: int = 200_000, threshold: float = 0.05, obb_enlarge: float = 1.05,
                           obb_method: str = "trimesh", seed: int = 0, normals: bool = False,
                           traj_file: str = "traj.txt") -> dict:
    """Cull, crop and score one scene.  ``mesh_space``: ``world`` (metres) or ``normalized`` (MonoSDF's
    frame; mapped with ``scale_mat_0`` of ``cameras.npz``)."""
    scan_dir = Path(scan_dir)
    rec = load_geometry(pred_path, what="reconstruction")
    if mesh_space == "normalized":
        rec = rec.transformed(read_npz_cameras(scan_dir / "cameras.npz").scale_mat)
    elif mesh_space != "world":
        raise ValueError(f"mesh_space must be 'normalized' or 'world', got {mesh_space!r}")
    if cull:
        rec = cull_frustum(rec, read_traj(scan_dir / traj_file), tuple(camera))
    gt = load_geometry(gt_path, what="ground-truth mesh")
    m = replica_metrics(rec, gt, n_samples=n_samples, threshold=threshold, obb_enlarge=obb_enlarge,
                        obb_method=obb_method, seed=seed, normals=normals)
    m["geometry"] = "mesh" if rec.is_mesh else "points"
    return m


# ----------------------------------------------------------------------------------------------------
# the driver's hooks: scenes, scoring, known views (murre.benchmarks.harness)


def specs(cfg: dict, keys: list) -> list[SceneSpec]:
    """The Replica scenes named by ``keys`` (the config's scene list)."""
    table = replica_scenes()
    root = Path(cfg["data_root"])
    out = []
    for k in keys:
        k = str(k)
        if k not in table:
            raise EvaluationError(f"Replica scene {k!r}: not in data/benchmarks/replica_scenes.csv ({sorted(table)})")
        r = table[k]
        out.append(SceneSpec(k, k, root / r["monosdf_scan"], {"gt_name": r["gt"], "monosdf_scan": r["monosdf_scan"]}))
    return out


def score(cfg: dict, spec: SceneSpec, pred: Path, ctx: dict) -> dict:
    """Score one Replica scene's prediction with the protocol in ``cfg.benchmark.protocol``."""
    p = cfg["benchmark"]["protocol"]
    gt = fill_template(cfg["benchmark"]["gt"], data_root=cfg["data_root"], gt_root=cfg["gt_root"] or cfg["data_root"],
                       gt_name=spec.extra["gt_name"], scene=spec.key)
    return evaluate_replica_scene(geometry_file(cfg, pred), spec.data_dir, gt, mesh_space=p["mesh_space"],
                                  camera=tuple(p["camera"]), cull=p["cull"], n_samples=p["n_samples"],
                                  threshold=p["threshold"], obb_enlarge=p["obb_enlarge"], obb_method=p["obb_method"],
                                  seed=cfg["seed"], normals=p["normals"], traj_file=p["traj_file"])


def views(cfg: dict, spec: SceneSpec):
    """(known views, image folder) of one Replica scene, for ``run=true`` (``benchmark.prepare``)."""
    pp = cfg["benchmark"]["prepare"]
    stride = int(pp["view_stride"])
    normalized = cfg["benchmark"]["protocol"]["mesh_space"] == "normalized"
    if pp["images"] == "monosdf":
        views = import_monosdf(spec.data_dir / "cameras.npz", image_dir=spec.data_dir, normalize=normalized,
                               source_size=tuple(pp["source_size"]))
        return views[::stride], spec.data_dir
    if pp["images"] != "nice_slam":
        raise EvaluationError(f"benchmark.prepare.images must be 'monosdf' or 'nice_slam', got {pp['images']!r}")
    if normalized:
        raise EvaluationError("prepare.images=nice_slam gives world-frame cameras: set benchmark.protocol.mesh_space=world")
    root = Path(fill_template(pp["nice_slam_root"], data_root=cfg["data_root"])) / spec.extra["gt_name"]
    img_dir = root / "results"
    imgs = sorted(p.name for p in img_dir.glob("frame*.jpg"))
    traj = read_traj(root / "traj.txt")
    if len(imgs) != len(traj):
        raise EvaluationError(f"{img_dir}: {len(imgs)} frames but {len(traj)} poses in traj.txt")
    W, H, fx, fy, cx, cy = cfg["benchmark"]["protocol"]["camera"]
    K = opencv_to_colmap_K(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]))
    views = [KnownView(n, int(W), int(H), K, invert_pose(T)) for n, T in zip(imgs, traj)]
    return views[::stride], img_dir
