"""Frames of an export: the SfM frame (default) or metres through the evaluation's similarity, and the
OpenCV -> OpenGL camera axes nerfstudio uses."""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from murre.evaluation.scene import Similarity
from murre.export.options import ExportError, ExportOptions

__all__ = ["MetricTransform", "metric_transform", "opencv_to_opengl_c2w", "resolve_frame"]


@dataclass(frozen=True)
class MetricTransform(Similarity):
    """x_metric = scale * R @ x_sfm + t (metres): the evaluation's similarity, expressed in metres."""

    def points(self, X: np.ndarray) -> np.ndarray:
        return self.apply(X)

    def cam_from_world(self, T: np.ndarray) -> np.ndarray:
        """The 3x4 world-to-camera pose of the same camera in the metric frame (camera axes kept, scaled)."""
        Rc, tc = np.asarray(T, np.float64)[:, :3], np.asarray(T, np.float64)[:, 3]
        Rn = Rc @ self.R.T
        return np.concatenate([Rn, (self.scale * tc - Rn @ self.t)[:, None]], axis=1)

    def to_dict(self) -> dict:
        return {"scale": float(self.scale), "R": np.asarray(self.R).tolist(), "t": np.asarray(self.t).tolist(),
                "source": self.source, "convention": "x_metres = scale * R @ x_sfm + t"}


def metric_transform(work_dir: Path | str, gt_unit_m: float = 1.0, metric_scale: float | None = None
                     ) -> MetricTransform | None:
    """The SfM -> metres transform: ``metric_scale`` when given, else the GT similarity of ``metrics.json``
    (written by the evaluation stage when the scene has ground truth) times ``gt_unit_m``; else None."""
    if metric_scale is not None:
        return MetricTransform(scale=float(metric_scale), source="given (metric_scale)")
    p = Path(work_dir) / "metrics.json"
    if not p.is_file():
        return None
    try:
        al = (json.loads(p.read_text()) or {}).get("alignment")
    except (OSError, ValueError, AttributeError):
        raise ExportError(f"{p}: cannot read the evaluation's metrics (delete it or rerun force=[evaluation])") from None
    if not al:
        return None
    try:
        R = np.asarray(al.get("R", np.eye(3)), np.float64)
        t = np.asarray(al.get("t", np.zeros(3)), np.float64)
        s = float(al.get("scale", 1.0))
    except (TypeError, ValueError):
        raise ExportError(f"{p}: alignment is not a similarity (scale, R 3x3, t 3)") from None
    if R.shape != (3, 3) or t.shape != (3,) or not (s > 0 and math.isfinite(s)) or not (np.isfinite(R).all() and np.isfinite(t).all()):
        raise ExportError(f"{p}: alignment is not a similarity (a finite scale > 0, R 3x3, t 3)")
    return MetricTransform(scale=s * gt_unit_m, R=R, t=t * gt_unit_m,
                           source=f"ground truth ({al.get('source', '?')}) x {gt_unit_m:g} m per GT unit")


def resolve_frame(work: Path, options: ExportOptions) -> tuple[MetricTransform | None, MetricTransform | None]:
    """(the transform to apply to the export, the metric transform if any)."""
    mt = metric_transform(work, options.gt_unit_m, options.metric_scale)
    if options.frame == "metric":
        if mt is None:
            raise ExportError(f"{work / 'metrics.json'}: frame=metric needs the scene's ground-truth alignment "
                              "(metrics.json from the evaluation stage) or metric_scale=<metres per SfM unit>")
        return mt, mt
    return None, mt


def opencv_to_opengl_c2w(cam_from_world: np.ndarray) -> np.ndarray:
    """4x4 camera-to-world with OpenGL camera axes (nerfstudio) from an OpenCV 3x4 world-to-camera pose."""
    T = np.eye(4)
    T[:3] = np.asarray(cam_from_world, np.float64)
    c2w = np.linalg.inv(T)
    c2w[:3, 1:3] *= -1.0
    return c2w
