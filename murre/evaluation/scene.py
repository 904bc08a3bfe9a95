"""Evaluation of a reconstruction against ground truth found in the scene folder.

Ground truth is optional and discovered automatically (or named in :class:`EvaluationOptions`):

* a mesh: ``SCENE/gt_mesh.ply`` or ``SCENE/gt/mesh.ply``;
* depth maps: ``SCENE/gt/depth/`` or ``SCENE/depth/``, one per view named ``<name>.npy``, ``<stem>.npy``
  (float, scene units) or ``<name>.png`` / ``<stem>.png`` (uint16, x ``gt_depth_scale``), 0 = invalid;
* the GT cameras: ``SCENE/sparse_gt/0`` or ``SCENE/gt/sparse`` (COLMAP model), needed when the
  reconstruction did not use the scene's known poses.

The reconstruction is brought into the GT frame by a similarity: the identity when SfM triangulated from
the scene's known poses, else Umeyama on the camera centres (reconstruction vs GT cameras, by name).
Distances are capped at ``max_distance`` (default 10 x the largest threshold) before averaging
(accuracy, completeness), as DTU caps at 20 mm.  Depth: AbsRel / RMSE / delta1 ... per view (prediction x scale vs GT; resized with nearest when an
undistortion changed the image size) and their mean.  Geometry: both surfaces are sampled
(:func:`murre.evaluation.sample_mesh_points`); the prediction is cropped to the GT bounding box
(grown by ``crop_margin``); GT samples no GT depth map sees are left out (``gt_visibility``, when GT depth
and cameras exist: a synthetic scene's ground disk far outside every view is not "missing");
accuracy / completeness / precision / recall / F-score at each threshold (GT units).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from murre.core.atomic import atomic_json
from murre.core.geometry import umeyama
from murre.depth.predict import depth_files, is_finished
from murre.evaluation.common import check_geometry_file
from murre.evaluation.metrics import depth_metrics, sample_mesh_points
from murre.fusion.views import read_depth_file
from murre.scene import SceneError, project_points, read_model, views_from_reconstruction
from murre.sfm import load_sfm

__all__ = ["EvaluationOptions", "GroundTruth", "find_ground_truth", "similarity_to_gt", "evaluate_reconstruction",
           "load_gt_depth", "gt_depth_file", "read_gt_depth_png", "check_gt_depth_shape", "Similarity"]


@dataclass
class EvaluationOptions:
    enabled: bool = True  # evaluate when the scene has ground truth
    gt_mesh: str | None = None
    gt_depth_dir: str | None = None
    gt_depth_scale: float = 0.001  # uint16 PNG ground-truth depth: scene units per unit (mm -> m)
    gt_cameras: str | None = None
    thresholds: list = field(default_factory=list)  # F-score thresholds (GT units); empty: threshold_fraction x GT diagonal
    threshold_fraction: float = 0.005
    num_samples: int = 300_000  # surface samples per mesh
    crop_to_gt_bbox: bool = True
    crop_margin: float | None = None  # GT units; None: the largest threshold
    gt_visibility: bool = True
    visibility_tolerance: float = 0.02  # relative depth tolerance of the GT visibility test
    max_distance: float | None = None  # distances are capped here (GT units); None: 10 x the largest threshold
    seed: int = 0

    def validate(self) -> None:
        def positive(v):
            return isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 and np.isfinite(v)

        if not positive(self.gt_depth_scale):
            raise ValueError(f"evaluation.gt_depth_scale must be a positive number, got {self.gt_depth_scale!r}")
        if not all(positive(t) for t in self.thresholds):
            raise ValueError(f"evaluation.thresholds must be positive numbers, got {self.thresholds!r}")
        if not positive(self.threshold_fraction):
            raise ValueError(f"evaluation.threshold_fraction must be a positive number, got {self.threshold_fraction!r}")
        if self.num_samples < 1:
            raise ValueError(f"evaluation.num_samples must be >= 1, got {self.num_samples!r}")
        for name in ("crop_margin", "max_distance"):
            v = getattr(self, name)
            if v is not None and not (positive(v) or v == 0):
                raise ValueError(f"evaluation.{name} must be a number >= 0 or null, got {v!r}")
        if not positive(self.visibility_tolerance):
            raise ValueError(f"evaluation.visibility_tolerance must be a positive number, got {self.visibility_tolerance!r}")


@dataclass
class GroundTruth:
    mesh: Path | None = None
    depth_dir: Path | None = None
    cameras: Path | None = None

    @property
    def any(self) -> bool:
        return self.mesh is not None or self.depth_dir is not None


@dataclass(frozen=True)
class Similarity:
    """x_gt = scale * R @ x + t."""

    scale: float = 1.0
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    source: str = "identity"
    residual: float = 0.0  # RMS camera-centre error after alignment (GT units)

    def apply(self, X: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(X, np.float64) @ self.R.T + self.t

    def to_dict(self) -> dict:
        return {"scale": self.scale, "R": np.asarray(self.R).tolist(), "t": np.asarray(self.t).tolist(),
                "source": self.source, "residual": self.residual}


def _first(*paths: Path) -> Path | None:
    return next((p for p in paths if p.exists()), None)


def find_ground_truth(scene_dir: Path | str, opt: EvaluationOptions) -> GroundTruth:
    s = Path(scene_dir)

    def given(p, what):
        if p is None:
            return None
        q = Path(p)
        q = q if q.is_absolute() else s / q
        if not q.exists():
            raise SceneError(f"{q}: ground-truth {what} does not exist")
        return q

    mesh = given(opt.gt_mesh, "mesh") or _first(s / "gt_mesh.ply", s / "gt" / "mesh.ply")
    depth = given(opt.gt_depth_dir, "depth folder") or _first(s / "gt" / "depth", s / "depth")
    if depth is not None and not depth.is_dir():
        depth = None
    cams = given(opt.gt_cameras, "camera model") or _first(s / "sparse_gt" / "0", s / "gt" / "sparse")
    return GroundTruth(mesh, depth, cams)


def gt_depth_file(gt: GroundTruth, name: str) -> Path | None:
    """The GT depth file of view ``name`` (``<name>.npy``, ``<stem>.npy``, ``<name>.png``, ``<stem>.png``) or None."""
    if gt.depth_dir is None:
        return None
    stem = Path(name).with_suffix("").as_posix()
    return next((p for cand in (f"{name}.npy", f"{stem}.npy", f"{name}.png", f"{stem}.png")
                 if (p := gt.depth_dir / cand).is_file()), None)


def read_gt_depth_png(path: Path, scale: float) -> np.ndarray:
    """A 1-channel (16-bit) PNG depth map x ``scale`` as float32.  Decoded with Pillow, which reports a
    truncated file (OpenCV's libpng prints a line naming no file); anything else is an error naming it."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            im.load()
            mode = im.mode
            d = np.asarray(im)
    except (OSError, ValueError, SyntaxError) as e:  # Pillow: truncated / not an image / bad chunks
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise SceneError(f"{path}: cannot decode ground-truth depth ({msg}): truncated or corrupt") from None
    if d.ndim != 2 or not np.issubdtype(d.dtype, np.number):
        raise SceneError(f"{path}: ground-truth depth must be a 1-channel (16-bit) PNG, got mode {mode} "
                         f"{'x'.join(map(str, d.shape))}")
    return (d.astype(np.float32) * scale).astype(np.float32)


def load_gt_depth(gt: GroundTruth, name: str, scale: float) -> np.ndarray | None:
    """The GT depth of view ``name`` (float32, 0 = invalid) or None."""
    p = gt_depth_file(gt, name)
    if p is None:
        return None
    if p.suffix == ".npy":
        return read_depth_file(p, what="ground-truth depth")
    return read_gt_depth_png(p, scale)


def check_gt_depth_shape(path: Path, gt_shape: tuple, pred_shape: tuple, name: str, tolerance: float = 0.05) -> None:
    """A GT depth map is the view's when its aspect ratio is the prediction's (within ``tolerance``,
    relative): the prediction is resized onto the GT grid, which would turn a transposed or foreign map
    into numbers about another image."""
    gh, gw = gt_shape[:2]
    ph, pw = pred_shape[:2]
    if min(gh, gw, ph, pw) <= 0 or abs((gw / gh) / (pw / ph) - 1) > tolerance:
        raise SceneError(f"{path}: ground-truth depth is {gh}x{gw} (HxW), the depth of view {name!r} is "
                         f"{ph}x{pw}: not the same image (aspect ratios differ by more than {100 * tolerance:g} %)")


def similarity_to_gt(rec_views, known_poses: bool, gt: GroundTruth) -> Similarity | None:
    """Reconstruction -> GT frame (see module docstring); None when it cannot be determined."""
    if gt.cameras is None:
        return Similarity() if known_poses else None
    gt_views = {v.name: v for v in views_from_reconstruction(read_model(gt.cameras))}
    common = [v for v in rec_views if v.name in gt_views]
    if known_poses and len(common) == 0:
        return Similarity()
    if len(common) < 3:
        return Similarity() if known_poses else None
    A = np.array([v.center for v in common])
    B = np.array([gt_views[v.name].center for v in common])
    s, R, t = umeyama(A, B, with_scale=True)
    res = float(np.sqrt(np.mean(np.sum((s * A @ R.T + t - B) ** 2, axis=1))))
    if known_poses and abs(s - 1) < 1e-6 and np.allclose(R, np.eye(3), atol=1e-6):
        return Similarity(source="identity (known poses)", residual=res)
    return Similarity(float(s), R, t, source=f"camera centres ({len(common)} views)", residual=res)


def _resize_nearest(a: np.ndarray, shape) -> np.ndarray:
    import cv2

    return cv2.resize(a, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)


def depth_pair(pred: np.ndarray, gt_depth: np.ndarray, scale: float) -> np.ndarray:
    """The prediction in GT units on the GT grid."""
    p = pred * scale
    if p.shape != gt_depth.shape:
        p = _resize_nearest(p, gt_depth.shape)
    return p


def _gt_visible(G: np.ndarray, gt: GroundTruth, opt: EvaluationOptions, names) -> np.ndarray | None:
    if gt.cameras is None or gt.depth_dir is None:
        return None
    vis = np.zeros(len(G), bool)
    seen = 0
    for v in views_from_reconstruction(read_model(gt.cameras)):
        if names is not None and v.name not in names:
            continue
        d = load_gt_depth(gt, v.name, opt.gt_depth_scale)
        if d is None:
            continue
        seen += 1
        h, w = d.shape
        K = np.array(v.K, dtype=np.float64)
        K[0] *= w / v.width
        K[1] *= h / v.height
        uv, z = project_points(K, v.cam_from_world, G)
        c, r = np.floor(uv[:, 0]), np.floor(uv[:, 1])
        ok = (z > 0) & (c >= 0) & (c < w) & (r >= 0) & (r < h)
        dd = np.zeros(len(G), np.float32)
        dd[ok] = d[r[ok].astype(int), c[ok].astype(int)]
        vis |= ok & (dd > 0) & (np.abs(dd - z) <= opt.visibility_tolerance * np.maximum(z, 1e-9))
    return vis if seen else None


def _nn(src: np.ndarray, tree, bound: float) -> np.ndarray:
    if len(src) == 0:
        return np.zeros(0)
    if tree is None:
        return np.full(len(src), bound)
    d, _ = tree.query(src, k=1, distance_upper_bound=bound, workers=-1)
    return np.minimum(d, bound)


def geometry_metrics(pred: np.ndarray, gt: np.ndarray, thresholds: list[float], max_distance: float) -> dict:
    """:func:`murre.evaluation.mesh_metrics` (same keys) per threshold, with the nearest-neighbour distances
    capped at ``max_distance`` and queried with that bound (a KD-tree query of a far floater is slow)."""
    from scipy.spatial import cKDTree

    pred = np.asarray(pred, np.float64).reshape(-1, 3)
    gt = np.asarray(gt, np.float64).reshape(-1, 3)
    d_acc = _nn(pred, cKDTree(gt) if len(gt) else None, max_distance)
    d_comp = _nn(gt, cKDTree(pred) if len(pred) else None, max_distance)
    out = {}
    for t in thresholds:
        acc = float(d_acc.mean()) if d_acc.size else float("inf")
        comp = float(d_comp.mean()) if d_comp.size else float("inf")
        prec = float(np.mean(d_acc < t)) if d_acc.size else 0.0
        rec = float(np.mean(d_comp < t)) if d_comp.size else 0.0
        f = 2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0
        out[f"{t:g}"] = {"accuracy": acc, "completeness": comp, "chamfer": 0.5 * (acc + comp), "precision": prec,
                         "recall": rec, "fscore": float(f), "threshold": float(t), "max_distance": float(max_distance),
                         "num_pred": int(len(d_acc)), "num_gt": int(len(d_comp))}
    return out


def _mesh_area(V, F) -> float:
    if len(F) == 0:
        return 0.0
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())


def evaluate_reconstruction(scene_dir: Path | str, work_dir: Path | str, opt: EvaluationOptions | None = None,
                            mesh_path: Path | None = None, points_path: Path | None = None,
                            log: Callable[[str], None] = print) -> dict | None:
    """Metrics of the reconstruction in ``work_dir`` against the scene's ground truth (None: no GT)."""
    import open3d as o3d

    opt = opt or EvaluationOptions()
    gt = find_ground_truth(scene_dir, opt)
    if not opt.enabled or not gt.any:
        return None
    work_dir = Path(work_dir)
    sfm = load_sfm(work_dir)
    views = views_from_reconstruction(sfm.reconstruction)
    known = str(sfm.summary.get("mode", "")).startswith("triangulation")
    sim = similarity_to_gt(views, known, gt)
    out: dict = {"ground_truth": {k: (str(v) if v is not None else None) for k, v in asdict(gt).items()},
                 "alignment": sim.to_dict() if sim is not None else None}
    if sim is None:
        log("warning: evaluation: the reconstruction cannot be put in the GT frame (unknown poses and no GT "
            "cameras in sparse_gt/0): geometry is not evaluated, depth is median-scaled per view")

    # depth
    per_view = {}
    for v in views:
        g = load_gt_depth(gt, v.name, opt.gt_depth_scale)
        if g is None or not is_finished(work_dir, v.name):
            continue
        pred = read_depth_file(depth_files(work_dir, v.name).depth)
        check_gt_depth_shape(gt_depth_file(gt, v.name), g.shape, pred.shape, v.name)
        if sim is not None:
            p = depth_pair(pred, g, sim.scale)
        else:
            p = depth_pair(pred, g, 1.0)
            m = (p > 0) & (g > 0)
            p = p * (np.median(g[m]) / np.median(p[m])) if m.any() else p
        m = depth_metrics(np.where(p > 0, p, np.nan), g)
        m["coverage"] = float(((p > 0) & (g > 0)).sum() / max((g > 0).sum(), 1))
        per_view[v.name] = m
    if per_view:
        keys = [k for k in next(iter(per_view.values())) if k != "num_pixels"]
        mean = {k: float(np.nanmean([m[k] for m in per_view.values()])) for k in keys}
        out["depth"] = {"mean": mean, "views": per_view, "median_scaled": sim is None}

    # geometry
    if gt.mesh is not None and sim is not None:
        gm = o3d.io.read_triangle_mesh(str(check_geometry_file(gt.mesh, "ground-truth mesh", SceneError)))
        GV, GF = np.asarray(gm.vertices), np.asarray(gm.triangles)
        if len(GF) == 0:
            raise SceneError(f"{gt.mesh}: ground-truth mesh has no triangles")
        lo, hi = GV.min(0), GV.max(0)
        diag = float(np.linalg.norm(hi - lo))
        thresholds = [float(t) for t in opt.thresholds] or [opt.threshold_fraction * diag]
        margin = opt.crop_margin if opt.crop_margin is not None else max(thresholds)
        cap = opt.max_distance if opt.max_distance is not None else 10 * max(thresholds)
        G = sample_mesh_points((GV, GF), opt.num_samples, seed=opt.seed)
        vis = _gt_visible(G, gt, opt, {v.name for v in views}) if opt.gt_visibility else None
        if vis is not None:
            G = G[vis]
        out["geometry"] = {"thresholds": thresholds, "gt_samples": int(len(G)), "gt_diagonal": diag, "max_distance": cap,
                           "gt_visibility_filter": vis is not None, "crop_to_gt_bbox": opt.crop_to_gt_bbox}

        def crop(P):
            if not opt.crop_to_gt_bbox:
                return P
            return P[((P >= lo - margin) & (P <= hi + margin)).all(1)]

        if mesh_path is not None and Path(mesh_path).is_file():
            m = o3d.io.read_triangle_mesh(str(check_geometry_file(mesh_path, "reconstructed mesh", SceneError)))
            V, F = sim.apply(np.asarray(m.vertices)), np.asarray(m.triangles)
            if len(F):
                # crop the triangles (by centroid) then sample: samples follow the kept surface's area
                cen = V[F].mean(1)
                keep = ((cen >= lo - margin) & (cen <= hi + margin)).all(1) if opt.crop_to_gt_bbox else np.ones(len(F), bool)
                F = F[keep]
            P = sample_mesh_points((V, F), opt.num_samples, seed=opt.seed + 1) if len(F) else np.zeros((0, 3))
            out["mesh"] = geometry_metrics(P, G, thresholds, cap)
            out["mesh_area_gt_units"] = _mesh_area(V, F)
        if points_path is not None and Path(points_path).is_file():
            pc = o3d.io.read_point_cloud(str(check_geometry_file(points_path, "reconstructed points", SceneError)))
            P = crop(sim.apply(np.asarray(pc.points)))
            if len(P) > opt.num_samples:
                P = P[np.random.default_rng(opt.seed).choice(len(P), opt.num_samples, replace=False)]
            out["points"] = geometry_metrics(P, G, thresholds, cap)
    return out


def write_metrics(path: Path, metrics: dict) -> None:
    atomic_json(path, metrics, indent=1, sort_keys=False, default=float)
