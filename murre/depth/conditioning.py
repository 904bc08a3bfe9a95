"""Conditioning maps from sparse SfM depth: normalisation, KNN densification, distance map.

One implementation shared by training and inference (``../shared/docs/method.md`` section 4):

* normalise per view over valid depths (optionally pre-clipped at ``max_depth``):
  ``d_min = 0.8 * P2``, ``d_max = 1.2 * P98``; ``n = (clip(d, d_min, d_max) - d_min) / (d_max - d_min)``;
* densify: every empty pixel gets the inverse-distance weighted mean of its ``k`` nearest valid pixels
  (Euclidean pixel distance); valid pixels keep their value;
* distance map: Euclidean distance to the nearest valid pixel / sqrt(H^2 + W^2) * 10;
* near outliers: as in the release, a point whose normalised value is <= 0 (depth at or below d_min)
  is then treated as empty (``keep_near_outliers=True``: kept, at 0).

Validity is carried by a boolean mask, never by the value 0 (an empty pixel and a kept point at 0 differ).

The KNN densification is exact and vectorised: :mod:`murre.depth.knn`.  The distance map runs on a
second thread meanwhile (OpenCV releases the GIL).
"""
from __future__ import annotations

import math
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, fields

import numpy as np

from murre.core.errors import ConfigError
from murre.core.schema import build_options
from murre.depth.knn import DEFAULT_KNN_K, knn_fill

__all__ = [
    "Normalization", "Conditioning", "EmptyConditioningWarning", "compute_normalization",
    "normalization_of_values",
    "DEFAULT_KNN_K", "MAX_KNN_K", "ConditioningConfig", "RELEASE", "distance_map", "build_conditioning",
]

# Constants of the released checkpoint's conditioning (method.md section 4).
LOW_PERCENTILE = 2.0
HIGH_PERCENTILE = 98.0
LOW_SCALE = 0.8
HIGH_SCALE = 1.2
MIN_RANGE = 1e-6
DISTANCE_SCALE = 10.0


#: KNN neighbours beyond this are refused: the densification holds (pixels per chunk x k) distances, and
#: averaging more than a few hundred points is no longer a densification of the sparse depth
MAX_KNN_K = 256


@dataclass
class ConditioningConfig:
    """The conditioning knobs (method.md section 4), one schema for training and inference.

    ``None`` is "the model's own": at inference (reconstruct's ``conditioning.*``, overrides of the checkpoint)
    the checkpoint's stored value; for a new model (training, the KNN baseline) the release's, :data:`RELEASE`.
    configs/train.yaml's ``conditioning`` group starts from :data:`RELEASE` (registered as ``conditioning/default``
    by :func:`murre.training.config.register_configs`), reconstruct's from ``ConditioningConfig()``; no YAML
    restates either.  A trained model's exported pipeline stores ``knn_k``, ``use_distance`` and
    ``keep_near_outliers``; ``max_depth`` is applied per call."""

    knn_k: int | None = None  # KNN densification neighbours; 0: no densification (the paper's k = 0 ablation)
    use_distance: bool | None = None  # the distance-map channel (False: zeros)
    max_depth: float | None = None  # clip the sparse depth here before normalisation (SfM units); None: no clip
    keep_near_outliers: bool | None = None  # False: points at or below d_min are dropped, as the release saw

    @classmethod
    def from_mapping(cls, values) -> "ConditioningConfig":
        """From a config mapping (None: all None); an unknown key or a value out of range is a
        :class:`~murre.core.errors.ConfigError` naming it."""
        if isinstance(values, cls):
            return values
        opts = build_options(cls, dict(values or {}), "conditioning")
        opts.validate()
        return opts

    def validate(self, where: str = "conditioning") -> None:
        k = self.knn_k
        if k is not None and not 0 <= k <= MAX_KNN_K:
            raise ConfigError(f"{where}.knn_k must be an integer in [0, {MAX_KNN_K}] (0: no densification), got {k}")
        m = self.max_depth
        if m is not None and not (m > 0 and math.isfinite(m)):
            raise ConfigError(f"{where}.max_depth must be a positive number or null, got {m!r}")

    def resolved(self, base=None) -> dict:
        """Every knob with a value: this config's, else ``base``'s (a checkpoint's pipeline config), else the
        release's (:data:`RELEASE`)."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if v is None and base is not None and base.get(f.name) is not None:
                v = base.get(f.name)
            out[f.name] = getattr(RELEASE, f.name) if v is None else v
        return out


#: the released checkpoint's conditioning (method.md section 4: k = 3, the distance map, near outliers dropped;
#: no depth clip): what a new model is trained with and what the KNN baseline densifies with by default
RELEASE = ConditioningConfig(knn_k=DEFAULT_KNN_K, use_distance=True, max_depth=None, keep_near_outliers=False)


class EmptyConditioningWarning(UserWarning):
    """A view has no valid sparse depth; its conditioning is constant."""


@dataclass(frozen=True)
class Normalization:
    """Per-view affine depth normalisation ``n = (clip(d) - d_min) / (d_max - d_min)``."""

    d_min: float
    d_max: float

    @property
    def range(self) -> float:
        return self.d_max - self.d_min

    def normalize(self, depth):
        """Works on numpy arrays and torch tensors alike."""
        if hasattr(depth, "clamp"):
            return (depth.clamp(self.d_min, self.d_max) - self.d_min) / self.range
        return (np.clip(depth, self.d_min, self.d_max) - self.d_min) / self.range

    def denormalize(self, n):
        return n * self.range + self.d_min


def compute_normalization(
    depth: np.ndarray,
    valid: np.ndarray | None = None,
    max_depth: float | None = None,
    low_percentile: float = LOW_PERCENTILE,
    high_percentile: float = HIGH_PERCENTILE,
    low_scale: float = LOW_SCALE,
    high_scale: float = HIGH_SCALE,
) -> Normalization | None:
    """Normalisation range from the valid depths; ``None`` when there is no valid depth."""
    d = np.asarray(depth)
    if valid is None:
        valid = np.isfinite(d) & (d > 0)
    vals = d[valid]
    if max_depth is not None:
        vals = np.minimum(vals, max_depth)
    return normalization_of_values(vals, low_percentile, high_percentile, low_scale, high_scale)


def normalization_of_values(
    vals: np.ndarray,
    low_percentile: float = LOW_PERCENTILE,
    high_percentile: float = HIGH_PERCENTILE,
    low_scale: float = LOW_SCALE,
    high_scale: float = HIGH_SCALE,
) -> Normalization | None:
    """Normalisation range of a 1-D array of valid (already clipped) depths; ``None`` when empty."""
    vals = np.asarray(vals, dtype=np.float64)
    if vals.size == 0:
        return None
    lo, hi = np.percentile(vals, [low_percentile, high_percentile])
    lo, hi = float(lo) * low_scale, float(hi) * high_scale
    if hi - lo < MIN_RANGE:
        hi = lo + MIN_RANGE
    return Normalization(lo, hi)


def distance_map(valid: np.ndarray, precise: bool = False) -> np.ndarray:
    """Distance to the nearest valid pixel, / image diagonal * 10 (OpenCV L2 transform, 5x5 mask).

    ``precise=True`` uses OpenCV's exact Euclidean transform instead of the 5x5 mask the released
    checkpoint was trained with.  No valid pixel: zeros (the release's convention).
    """
    import cv2

    valid = np.asarray(valid, dtype=bool)
    H, W = valid.shape
    if not valid.any():
        return np.zeros((H, W), np.float32)
    src = (~valid).view(np.uint8)  # 0 at valid pixels, 1 elsewhere
    dist = cv2.distanceTransform(src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE if precise else 5)
    dist *= np.float32(DISTANCE_SCALE / math.sqrt(H * H + W * W))
    return dist.astype(np.float32, copy=False)


@dataclass
class Conditioning:
    """What the depth model is conditioned on, for one view at one resolution."""

    dense: np.ndarray  # (H, W) float32 in [0, 1]: normalised, KNN-densified sparse depth
    distance: np.ndarray  # (H, W) float32: distance map
    sparse: np.ndarray  # (H, W) float32: normalised sparse depth (meaningful where valid)
    valid: np.ndarray  # (H, W) bool: pixels whose SfM point takes part in the conditioning
    normalization: Normalization
    dropped: np.ndarray | None = None  # (H, W) bool: near outliers left out (n <= 0), see build_conditioning

    @property
    def num_points(self) -> int:
        return int(self.valid.sum())

    @property
    def num_dropped(self) -> int:
        return 0 if self.dropped is None else int(self.dropped.sum())


def build_conditioning(
    sparse_depth: np.ndarray,
    valid: np.ndarray | None = None,
    knn_k: int = DEFAULT_KNN_K,
    use_distance: bool = RELEASE.use_distance,
    max_depth: float | None = None,
    normalization: Normalization | None = None,
    on_empty: str = "warn",
    precise_distance: bool = False,
    keep_near_outliers: bool = RELEASE.keep_near_outliers,
) -> Conditioning:
    """Normalise, densify and compute the distance map of one view's sparse depth.

    ``sparse_depth`` (H, W): depth where ``valid`` (default: finite and > 0).  ``knn_k=0`` disables the
    densification (empty pixels stay 0, the paper's "k=0" ablation); ``use_distance=False`` gives a zero
    distance map.  ``normalization`` overrides the range (e.g. to reuse a view's range elsewhere).
    ``on_empty``: "warn" (constant map + :class:`EmptyConditioningWarning`) or "raise" (``ValueError``).

    Near outliers, as the released checkpoint was trained and evaluated (method.md section 4): the range
    comes from all valid points, but a point whose normalised value is <= 0 (depth at or below d_min =
    0.8 x P2) is then treated as empty, like the release's clipped map: it takes part neither in the
    densification nor in the distance map, and its pixel is densified from the others (``dropped`` marks
    it; ``valid`` no longer does).  Points above d_max stay, at 1.  ``keep_near_outliers=True`` keeps
    such points as valid points at 0 instead (this project's earlier rule; not what the release saw).
    """
    d = np.asarray(sparse_depth, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"sparse_depth must be (H, W), got shape {d.shape}")
    if on_empty not in ("warn", "raise"):
        raise ValueError(f"on_empty must be 'warn' or 'raise', got {on_empty!r}")
    if valid is None:
        valid = np.isfinite(d) & (d > 0)
        ys, xs = np.nonzero(valid)
        pd = d[ys, xs]
    else:
        valid = np.array(valid, dtype=bool)  # a copy: the Conditioning owns its mask
        if valid.shape != d.shape:
            raise ValueError(f"valid mask shape {valid.shape} != sparse_depth shape {d.shape}")
        ys, xs = np.nonzero(valid)
        pd = d[ys, xs]
        finite = np.isfinite(pd)
        if not finite.all():  # a non-finite depth is not a point
            valid[ys[~finite], xs[~finite]] = False
            ys, xs, pd = ys[finite], xs[finite], pd[finite]
    H, W = d.shape
    if max_depth is not None:
        pd = np.minimum(pd, np.float32(max_depth))
    norm = normalization or normalization_of_values(pd)
    dropped = np.zeros((H, W), bool)
    if norm is None:
        return _empty_conditioning("no valid sparse depth in this view: conditioning is constant", on_empty,
                                   valid, dropped, Normalization(0.0, 1.0))
    pn = norm.normalize(pd).astype(np.float32, copy=False)
    if not keep_near_outliers:
        near = pn <= 0  # the release's rule: a pixel whose normalised value is <= 0 is empty
        if near.any():
            dropped[ys[near], xs[near]] = True
            valid[ys[near], xs[near]] = False
            ys, xs, pn = ys[~near], xs[~near], pn[~near]
            if xs.size == 0:  # (only with a given normalization: d_min < P2 keeps the bulk of the points)
                return _empty_conditioning(f"all {int(near.sum())} sparse points lie at or below d_min = "
                                           f"{norm.d_min:.6g}: conditioning is constant", on_empty, valid,
                                           dropped, norm)
    sparse_n = np.zeros((H, W), np.float32)
    sparse_n[ys, xs] = pn
    # OpenCV releases the GIL: the distance map runs beside the densification (a fresh thread per call, so
    # forked data-loader workers hold no pool).
    with ThreadPoolExecutor(max_workers=1) as pool:
        dist_job = pool.submit(distance_map, valid, precise=precise_distance) if use_distance else None
        dense = knn_fill(xs, ys, pn, (H, W), k=knn_k) if knn_k > 0 else sparse_n.copy()
        dist = dist_job.result() if dist_job is not None else np.zeros((H, W), np.float32)
    return Conditioning(dense=dense, distance=dist, sparse=sparse_n, valid=valid, normalization=norm,
                        dropped=dropped)


def _empty_conditioning(msg: str, on_empty: str, valid: np.ndarray, dropped: np.ndarray,
                        norm: Normalization) -> Conditioning:
    if on_empty == "raise":
        raise ValueError(msg)
    warnings.warn(msg, EmptyConditioningWarning, stacklevel=3)
    zeros = np.zeros(valid.shape, np.float32)
    return Conditioning(zeros, zeros.copy(), zeros.copy(), valid, norm, dropped)
