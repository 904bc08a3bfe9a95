"""Conditioning maps from sparse SfM depth: normalisation, KNN densification, distance map.

One implementation shared by training and inference (``../shared/docs/method.md`` section 4):

* normalise per view over valid depths (optionally pre-clipped at ``max_depth``):
  ``d_min = 0.8 * P2``, ``d_max = 1.2 * P98``; ``n = (clip(d, d_min, d_max) - d_min) / (d_max - d_min)``;
* densify: every empty pixel gets the inverse-distance weighted mean of its ``k`` nearest valid pixels
  (Euclidean pixel distance); valid pixels keep their value;
* distance map: Euclidean distance to the nearest valid pixel / sqrt(H^2 + W^2) * 10.

Validity is carried by a boolean mask, never by the value 0 (a valid point clipped to ``d_min``
normalises to exactly 0 and stays valid).

The KNN densification is exact and vectorised: pixels are processed in square blocks; for each block
the ``C`` nearest points of its centre are found with a KD-tree, and if the C-th of them is farther
than the k-th plus the block diameter, those C points provably contain the k nearest points of every
pixel of the block, whose distances are then computed densely.  Blocks failing the test fall back to
per-pixel KD-tree queries.  See ``scripts/bench_conditioning.py``.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

__all__ = [
    "Normalization", "Conditioning", "EmptyConditioningWarning", "compute_normalization",
    "knn_densify", "knn_densify_reference", "distance_map", "build_conditioning",
]

# Constants of the released checkpoint's conditioning (method.md section 4).
LOW_PERCENTILE = 2.0
HIGH_PERCENTILE = 98.0
LOW_SCALE = 0.8
HIGH_SCALE = 1.2
MIN_RANGE = 1e-6
DISTANCE_SCALE = 10.0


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
    d = np.asarray(depth, dtype=np.float64)
    if valid is None:
        valid = np.isfinite(d) & (d > 0)
    vals = d[valid]
    if max_depth is not None:
        vals = np.minimum(vals, max_depth)
    if vals.size == 0:
        return None
    lo, hi = np.percentile(vals, [low_percentile, high_percentile])
    lo, hi = float(lo) * low_scale, float(hi) * high_scale
    if hi - lo < MIN_RANGE:
        hi = lo + MIN_RANGE
    return Normalization(lo, hi)


def _points_of(valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ys, xs = np.nonzero(valid)
    return xs, ys


def knn_densify_reference(values: np.ndarray, valid: np.ndarray, k: int = 3) -> np.ndarray:
    """Plain per-pixel KD-tree query over every empty pixel (the release's approach); for tests/benchmarks."""
    from scipy.spatial import cKDTree

    H, W = valid.shape
    xs, ys = _points_of(valid)
    out = np.asarray(values, dtype=np.float32).copy()
    if xs.size == 0:
        return np.zeros((H, W), np.float32)
    k = min(k, xs.size)
    tree = cKDTree(np.stack([xs, ys], 1).astype(np.float64))
    ey, ex = np.nonzero(~valid)
    d, i = tree.query(np.stack([ex, ey], 1).astype(np.float64), k=k)
    d = d.reshape(len(ex), k)
    i = i.reshape(len(ex), k)
    w = 1.0 / d
    pv = out[ys, xs].astype(np.float64)
    out[ey, ex] = ((w * pv[i]).sum(1) / w.sum(1)).astype(np.float32)
    return out


def _auto_block(n_points: int, H: int, W: int) -> int:
    spacing = math.sqrt(H * W / max(n_points, 1))
    return int(np.clip(round(0.5 * spacing), 3, 12))


def knn_densify(
    values: np.ndarray,
    valid: np.ndarray,
    k: int = 3,
    block: int | None = None,
    candidates: int = 16,
) -> np.ndarray:
    """Exact inverse-distance weighted KNN fill of empty pixels (valid pixels keep their value).

    ``values`` (H, W) holds the (normalised) depth at ``valid`` pixels.  With fewer than ``k`` valid
    pixels all of them are used.  Returns float32 (H, W); all zeros when nothing is valid.
    Ties between equidistant neighbours are broken towards the point nearer the block centre.
    """
    from scipy.spatial import cKDTree

    valid = np.asarray(valid, dtype=bool)
    H, W = valid.shape
    values = np.asarray(values, dtype=np.float32)
    ys, xs = np.nonzero(valid)
    n = xs.size
    if n == 0:
        return np.zeros((H, W), np.float32)
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    k = min(k, n)
    C = min(max(candidates, k + 1), n)
    if C > 31:
        raise ValueError("candidates must be <= 31")
    pts = np.stack([xs, ys], 1)
    pvals = values[ys, xs]
    tree = cKDTree(pts.astype(np.float64))
    s = block or _auto_block(n, H, W)
    nby, nbx = -(-H // s), -(-W // s)
    # Block origins (integer) and centres; any pixel of a block is within `half_diag` of its centre.
    oy0, ox0 = np.meshgrid(np.arange(nby) * s, np.arange(nbx) * s, indexing="ij")
    origins = np.stack([ox0.ravel(), oy0.ravel()], 1)
    centres = origins + (s - 1) / 2.0
    half_diag = (s - 1) / math.sqrt(2.0)
    dc, ic = tree.query(centres, k=C, workers=-1)
    dc = dc.reshape(len(centres), C)
    ic = ic.reshape(len(centres), C)
    # Every point that can be among the k nearest of a pixel of the block lies within
    # d_k(centre) + 2 * half_diag of the centre; `need` counts them (KD-tree results are sorted).
    need = (dc <= (dc[:, k - 1:k] + 2.0 * half_diag + 1e-9)).sum(1)
    resolved = need < C if C < n else np.ones(len(centres), bool)
    need = np.where(resolved, need, C)

    P = s * s
    oy, ox = np.divmod(np.arange(P), s)
    offs = np.arange(s, dtype=np.int32)
    out = np.empty((nby * nbx, P), dtype=np.float32)
    pts32 = pts.astype(np.int32)
    big = np.iinfo(np.int32).max
    # Plain numpy (single-threaded elementwise work): thread-pool libraries degrade badly when the
    # cores are shared, and these are memory-bound integer ops anyway.
    for m in np.unique(need[resolved]):
        m = int(m)
        b = np.nonzero(resolved & (need == m))[0]
        cand = ic[b, :m]  # (B, m) point indices
        rel = pts32[cand] - origins[b].astype(np.int32)[:, None, :]  # (B, m, 2)
        # Exact integer keys d2 * 32 + slot; separable: (ox - rx)^2 and (oy - ry)^2 tables per candidate.
        tx = (offs[None, None, :] - rel[:, :, 0:1]) ** 2 * 32  # (B, m, s)
        ty = (offs[None, None, :] - rel[:, :, 1:2]) ** 2 * 32 + np.arange(m, dtype=np.int32)[None, :, None]

        def key(j):
            return (ty[:, j, :, None] + tx[:, j, None, :]).reshape(len(b), P)

        if m == k:  # the k nearest are the same for the whole block: no selection needed
            best = [key(j) for j in range(k)]
        else:  # running sorted k smallest keys over the m candidates
            best = [np.full((len(b), P), big, dtype=np.int32) for _ in range(k)]
            for j in range(m):
                kj = key(j)
                for r in range(k):
                    lo = np.minimum(best[r], kj)
                    if r < k - 1:
                        kj = np.maximum(best[r], kj, out=kj)
                    best[r] = lo
        num = np.zeros((len(b), P), np.float32)
        den = np.zeros((len(b), P), np.float32)
        vals_b = pvals[cand].ravel()  # (B * m,)
        row0 = (np.arange(len(b), dtype=np.int32) * m)[:, None]
        for r in range(k):
            w = 1.0 / np.sqrt(np.maximum((best[r] >> 5).astype(np.float32), 1e-12))
            v = vals_b[row0 + (best[r] & 31)]
            num += w * v
            den += w
        out[b] = num / den

    bad = np.nonzero(~resolved)[0]
    if bad.size:
        q = (origins[bad][:, None, :] + np.stack([ox, oy], 1)[None]).reshape(-1, 2).astype(np.float64)
        d, i = tree.query(q, k=k, workers=-1)
        d = np.maximum(d.reshape(len(q), k), 1e-6)
        i = i.reshape(len(q), k)
        w = 1.0 / d
        pv = pvals
        out[bad] = ((w * pv[i]).sum(1) / w.sum(1)).astype(np.float32).reshape(len(bad), P)

    dense = out.reshape(nby, nbx, s, s).transpose(0, 2, 1, 3).reshape(nby * s, nbx * s)[:H, :W]
    dense = np.ascontiguousarray(dense)
    dense[valid] = values[valid]
    return dense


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
    src = np.where(valid, 0, 1).astype(np.uint8)
    dist = cv2.distanceTransform(src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE if precise else 5)
    return (dist * (DISTANCE_SCALE / math.sqrt(H * H + W * W))).astype(np.float32)


@dataclass
class Conditioning:
    """What the depth model is conditioned on, for one view at one resolution."""

    dense: np.ndarray  # (H, W) float32 in [0, 1]: normalised, KNN-densified sparse depth
    distance: np.ndarray  # (H, W) float32: distance map
    sparse: np.ndarray  # (H, W) float32: normalised sparse depth (meaningful where valid)
    valid: np.ndarray  # (H, W) bool: pixels with an SfM point
    normalization: Normalization

    @property
    def num_points(self) -> int:
        return int(self.valid.sum())


def build_conditioning(
    sparse_depth: np.ndarray,
    valid: np.ndarray | None = None,
    k: int = 3,
    use_distance: bool = True,
    max_depth: float | None = None,
    normalization: Normalization | None = None,
    on_empty: str = "warn",
    precise_distance: bool = False,
) -> Conditioning:
    """Normalise, densify and compute the distance map of one view's sparse depth.

    ``sparse_depth`` (H, W): depth where ``valid`` (default: finite and > 0).  ``k=0`` disables the
    densification (empty pixels stay 0, the paper's "k=0" ablation); ``use_distance=False`` gives a zero
    distance map.  ``normalization`` overrides the range (e.g. to reuse a view's range elsewhere).
    ``on_empty``: "warn" (constant map + :class:`EmptyConditioningWarning`) or "raise" (``ValueError``).
    """
    d = np.asarray(sparse_depth, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"sparse_depth must be (H, W), got shape {d.shape}")
    if valid is None:
        valid = np.isfinite(d) & (d > 0)
    else:
        valid = np.asarray(valid, dtype=bool) & np.isfinite(d)
        if valid.shape != d.shape:
            raise ValueError(f"valid mask shape {valid.shape} != sparse_depth shape {d.shape}")
    norm = normalization or compute_normalization(d, valid, max_depth=max_depth)
    H, W = d.shape
    if norm is None:
        msg = "no valid sparse depth in this view: conditioning is constant"
        if on_empty == "raise":
            raise ValueError(msg)
        if on_empty != "warn":
            raise ValueError(f"on_empty must be 'warn' or 'raise', got {on_empty!r}")
        warnings.warn(msg, EmptyConditioningWarning, stacklevel=2)
        zeros = np.zeros((H, W), np.float32)
        return Conditioning(zeros, zeros.copy(), zeros.copy(), valid, Normalization(0.0, 1.0))
    dv = np.minimum(d, max_depth) if max_depth is not None else d
    sparse_n = np.where(valid, norm.normalize(np.nan_to_num(dv, nan=0.0)), 0.0).astype(np.float32)
    dense = knn_densify(sparse_n, valid, k=k) if k > 0 else sparse_n.copy()
    dist = distance_map(valid, precise=precise_distance) if use_distance else np.zeros((H, W), np.float32)
    return Conditioning(dense=dense, distance=dist, sparse=sparse_n, valid=valid, normalization=norm)
