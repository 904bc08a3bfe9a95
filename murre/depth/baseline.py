"""The depth baseline without a model: each view's SfM depth, KNN-densified (no learning).

Per view: the sparse points (``WORK/sparse/<name>.npz``, optionally filtered by reprojection error and
track length) are rasterised at the image resolution and go through the very conditioning code the
model sees (:func:`murre.depth.conditioning.build_conditioning`: normalise, k-nearest inverse-distance
densification), then are de-normalised back to SfM units.  The result already agrees with the SfM depth
at the points, so the alignment is the identity.  ``uncertainty="knn_spread"`` also writes, as the
"uncertainty", the inverse-distance weighted standard deviation of the ``k`` neighbours' depths: large
across depth discontinuities, where the interpolation is least trustworthy.

Views with fewer than ``min_points`` points get an empty (all-invalid) depth map and a warning.
The files are the depth model's: :class:`BaselineSource` runs through :func:`murre.depth.predict.predict_scene`, the
loop the model's views go through, so fusion reads both alike.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import asdict, dataclass, field
from typing import Sequence

import numpy as np

from murre.depth.align import Alignment
from murre.depth.conditioning import (
    DEFAULT_KNN_K,
    ConditioningConfig,
    EmptyConditioningWarning,
    Normalization,
    build_conditioning,
)

__all__ = ["BaselineOptions", "DepthOutput", "baseline_depth", "knn_spread", "BaselineSource", "UNCERTAINTY_MODES"]

UNCERTAINTY_MODES = ("none", "knn_spread")


@dataclass
class BaselineOptions:
    """The baseline's own options; its densification is the conditioning's (``conditioning.*``:
    :class:`murre.depth.conditioning.ConditioningConfig`, the release's k = 3 by default)."""

    max_reprojection_error: float | None = None  # drop SfM points above this error (px)
    min_track_length: int | None = None  # drop SfM points seen in fewer images
    min_points: int = 10  # views with fewer points get no depth
    uncertainty: str = "knn_spread"  # none | knn_spread

    def validate(self) -> None:
        if self.uncertainty not in UNCERTAINTY_MODES:
            raise ValueError(f"baseline uncertainty must be one of {UNCERTAINTY_MODES}, got {self.uncertainty!r}")
        if self.min_points < 1:
            raise ValueError(f"baseline min_points must be >= 1, got {self.min_points}")


@dataclass
class DepthOutput:
    """What :func:`murre.depth.predict.write_depth_outputs` needs (the fields of ``MurrePipelineOutput`` it reads)."""

    depth: np.ndarray
    uncertainty: np.ndarray | None
    normalization: object
    alignment: object
    timings: dict = field(default_factory=dict)
    note: str | None = None


def knn_spread(depth: np.ndarray, valid: np.ndarray, k: int = DEFAULT_KNN_K) -> np.ndarray:
    """Per pixel, the inverse-distance weighted std of the depths of its ``k`` nearest valid pixels."""
    from scipy.spatial import cKDTree

    H, W = valid.shape
    ys, xs = np.nonzero(valid)
    if len(xs) < 2:
        return np.zeros((H, W), np.float32)
    k = min(k, len(xs))
    tree = cKDTree(np.stack([xs, ys], 1).astype(np.float64))
    zp = depth[ys, xs].astype(np.float64)
    out = np.empty((H, W), np.float32)
    rows = max(1, (1 << 20) // W)  # about a million pixels per query: bounded memory for large images
    for r0 in range(0, H, rows):
        gy, gx = np.mgrid[r0:min(H, r0 + rows), 0:W]
        d, i = tree.query(np.stack([gx.ravel(), gy.ravel()], 1).astype(np.float64), k=k, workers=-1)
        d, i = d.reshape(-1, k), i.reshape(-1, k)
        z = zp[i]
        w = 1.0 / np.maximum(d, 1.0)
        m = (w * z).sum(1) / w.sum(1)
        out[r0:r0 + gy.shape[0]] = np.sqrt((w * (z - m[:, None]) ** 2).sum(1) / w.sum(1)).reshape(gy.shape)
    return out


def baseline_depth(points, width: int, height: int, options: BaselineOptions | None = None,
                   conditioning: ConditioningConfig | None = None) -> DepthOutput:
    """KNN-densified SfM depth of one view (``points``: :class:`murre.depth.sparse.ViewPoints`) at (width, height);
    ``conditioning``: ``knn_k`` (0: the sparse depth alone), ``max_depth``, ``keep_near_outliers`` (None: the
    release's)."""

    opt = options or BaselineOptions()
    cfg = ConditioningConfig.from_mapping(conditioning).resolved()
    t0 = time.perf_counter()
    vp = points.filter(opt.max_reprojection_error, opt.min_track_length)
    sparse, valid = vp.rasterize(width, height)
    n = int(valid.sum())
    if n < opt.min_points:
        empty = np.zeros((height, width), np.float32)
        return DepthOutput(empty, None, Normalization(0.0, 1.0), Alignment(method="none"),
                           {"total": time.perf_counter() - t0},
                           note=f"only {n} SfM point(s) (< min_points={opt.min_points}): no depth")
    if cfg["knn_k"] == 0:  # the "k = 0" ablation: only the SfM pixels have depth
        return DepthOutput(np.where(valid, sparse, 0.0).astype(np.float32), None, Normalization(0.0, 1.0),
                           Alignment(method="none", num_points=n, num_inliers=n), {"total": time.perf_counter() - t0})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", EmptyConditioningWarning)
        cond = build_conditioning(sparse, valid, knn_k=cfg["knn_k"], use_distance=False, max_depth=cfg["max_depth"],
                                  keep_near_outliers=cfg["keep_near_outliers"])
    depth = cond.normalization.denormalize(cond.dense).astype(np.float32)
    unc = knn_spread(sparse, cond.valid, cfg["knn_k"]) if opt.uncertainty == "knn_spread" else None  # the points used
    return DepthOutput(depth, unc, cond.normalization, Alignment(method="none", num_points=n, num_inliers=n),
                       {"total": time.perf_counter() - t0})


class BaselineSource:
    """The baseline as a depth source of :func:`murre.depth.predict.predict_scene` (the one per-view loop): depth
    from each view's SfM points alone, no image is read."""

    source_name = "baseline"
    reads_images = False

    def __init__(self, options: BaselineOptions | None = None, conditioning: ConditioningConfig | None = None):
        self.options = options or BaselineOptions()
        self.conditioning = ConditioningConfig.from_mapping(conditioning)

    def depth_settings(self) -> dict:
        """What the depth sidecars record as the source's settings (every option, the densification's too)."""
        cond = self.conditioning.resolved()
        return {**asdict(self.options), **{k: cond[k] for k in ("knn_k", "max_depth", "keep_near_outliers")}}

    def predict_views(self, images, points: Sequence, sizes: Sequence[tuple[int, int]], **_) -> list[DepthOutput]:
        """Depth of each view (``images`` unused: None) at its (width, height) in ``sizes``."""
        return [baseline_depth(vp, int(w), int(h), self.options, self.conditioning)
                for vp, (w, h) in zip(points, sizes)]
