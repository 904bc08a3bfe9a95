"""Depth and geometry metrics (vectorised; KD-trees from scipy).

Depth: AbsRel, SqRel, RMSE, RMSE-log, delta1-3 over a mask.  Geometry: accuracy (pred -> GT distance),
completeness (GT -> pred), Chamfer (their mean), precision / recall (fraction under a threshold) and
F-score, on point sets (sample meshes first with :func:`sample_mesh_points`).
"""
from __future__ import annotations

import numpy as np

__all__ = ["depth_metrics", "nn_distances", "mesh_metrics", "sample_mesh_points", "DEPTH_METRICS",
           "GEOMETRY_METRICS"]

DEPTH_METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3")
GEOMETRY_METRICS = ("accuracy", "completeness", "chamfer", "precision", "recall", "fscore")


def depth_metrics(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None,
                  min_depth: float = 1e-6, max_depth: float | None = None) -> dict[str, float]:
    """Standard monocular-depth metrics over ``mask & gt > min_depth (& gt <= max_depth) & finite``.

    ``pred`` is not clipped here (protocols that clip, e.g. Waymo at 80 m, do so before calling).
    Returns NaN metrics and ``num_pixels = 0`` when no pixel is valid.
    """
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} differ in shape")
    m = np.isfinite(gt) & np.isfinite(pred) & (gt > min_depth)
    if max_depth is not None:
        m &= gt <= max_depth
    if mask is not None:
        m &= np.asarray(mask, bool)
    n = int(m.sum())
    if n == 0:
        return {**{k: float("nan") for k in DEPTH_METRICS}, "num_pixels": 0}
    p, g = pred[m], gt[m]
    ratio = np.maximum(p, 1e-12) / g
    thresh = np.maximum(ratio, 1 / ratio)
    plog = np.log(np.maximum(p, 1e-12))
    return {
        "abs_rel": float(np.mean(np.abs(p - g) / g)),
        "sq_rel": float(np.mean((p - g) ** 2 / g)),
        "rmse": float(np.sqrt(np.mean((p - g) ** 2))),
        "rmse_log": float(np.sqrt(np.mean((plog - np.log(g)) ** 2))),
        "delta1": float(np.mean(thresh < 1.25)),
        "delta2": float(np.mean(thresh < 1.25 ** 2)),
        "delta3": float(np.mean(thresh < 1.25 ** 3)),
        "num_pixels": n,
    }


def nn_distances(src: np.ndarray, dst: np.ndarray, workers: int = -1,
                 max_distance: float | None = None) -> np.ndarray:
    """Distance from every point of ``src`` to its nearest neighbour in ``dst``.

    With ``max_distance`` the KD-tree search is bounded (much faster for far-away points) and distances
    beyond it are returned as ``max_distance``.
    """
    from scipy.spatial import cKDTree

    src = np.asarray(src, np.float64).reshape(-1, 3)
    dst = np.asarray(dst, np.float64).reshape(-1, 3)
    if len(dst) == 0:
        return np.full(len(src), np.inf if max_distance is None else float(max_distance))
    if len(src) == 0:
        return np.zeros(0)
    if max_distance is None:
        d, _ = cKDTree(dst).query(src, k=1, workers=workers)
        return d
    d, _ = cKDTree(dst).query(src, k=1, workers=workers, distance_upper_bound=float(max_distance))
    return np.minimum(d, max_distance)


def mesh_metrics(pred_points: np.ndarray, gt_points: np.ndarray, threshold: float,
                 max_distance: float | None = None) -> dict[str, float]:
    """Accuracy / completeness / Chamfer / precision / recall / F-score between two point sets.

    ``max_distance`` caps the distances before averaging (DTU's 20 mm cap); precision and recall count
    distances ``< threshold``.
    """
    d_acc = nn_distances(pred_points, gt_points, max_distance=max_distance)
    d_comp = nn_distances(gt_points, pred_points, max_distance=max_distance)
    acc = float(np.mean(d_acc)) if d_acc.size else float("inf")
    comp = float(np.mean(d_comp)) if d_comp.size else float("inf")
    prec = float(np.mean(d_acc < threshold)) if d_acc.size else 0.0
    rec = float(np.mean(d_comp < threshold)) if d_comp.size else 0.0
    f = 2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0
    return {"accuracy": acc, "completeness": comp, "chamfer": 0.5 * (acc + comp), "precision": prec,
            "recall": rec, "fscore": float(f), "threshold": float(threshold),
            "num_pred": int(len(d_acc)), "num_gt": int(len(d_comp))}


def sample_mesh_points(mesh, n: int, seed: int = 0) -> np.ndarray:
    """``n`` points sampled uniformly on a triangle mesh's surface (area-weighted), seeded.

    ``mesh`` is an Open3D TriangleMesh or a (vertices (V,3), triangles (F,3)) pair.
    """
    if isinstance(mesh, tuple):
        V, F = (np.asarray(a) for a in mesh)
    else:
        V, F = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    if len(F) == 0:
        return V.astype(np.float64).copy()
    rng = np.random.default_rng(seed)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    tri = rng.choice(len(F), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w0, w1, w2 = 1 - s, s * (1 - r2), s * r2
    return (w0[:, None] * a[tri] + w1[:, None] * b[tri] + w2[:, None] * c[tri]).astype(np.float64)
