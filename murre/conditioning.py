"""Conditioning maps from sparse SfM depth: normalisation, KNN densification, distance map.

One implementation shared by training and inference (``../shared/docs/method.md`` section 4):

* normalise per view over valid depths (optionally pre-clipped at ``max_depth``):
  ``d_min = 0.8 * P2``, ``d_max = 1.2 * P98``; ``n = (clip(d, d_min, d_max) - d_min) / (d_max - d_min)``;
* densify: every empty pixel gets the inverse-distance weighted mean of its ``k`` nearest valid pixels
  (Euclidean pixel distance); valid pixels keep their value;
* distance map: Euclidean distance to the nearest valid pixel / sqrt(H^2 + W^2) * 10.

Validity is carried by a boolean mask, never by the value 0 (a valid point clipped to ``d_min``
normalises to exactly 0 and stays valid).

The KNN densification is exact and vectorised (:func:`knn_fill`): pixels are processed in square blocks;
for each block the ``C`` nearest points of its centre are found with a KD-tree, and if the C-th of them
is farther than the k-th plus the block diameter, the first m of them (those within that bound)
provably contain the k nearest points of every pixel of the block.  Blocks are grouped by m and their
pixels processed a cache-sized chunk at a time: each candidate's integer key (squared distance, then
its slot) comes from two separable tables, a min/max network keeps the k smallest keys, and the keys'
low bits index the candidates' values.  Blocks failing the test take per-pixel KD-tree queries.
``scripts/bench_conditioning.py`` measures it against the release's per-pixel query.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

__all__ = [
    "Normalization", "Conditioning", "EmptyConditioningWarning", "compute_normalization",
    "normalization_of_values",
    "knn_densify", "knn_fill", "knn_densify_reference", "distance_map", "build_conditioning",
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


def _auto_block(n_points: int, H: int, W: int) -> tuple[int, int]:
    """Block side and candidate count for a point density (measured with scripts/bench_conditioning.py):
    blocks of about half the mean point spacing, at least 5 px; more candidates when blocks are larger
    than that relative to the spacing (dense points)."""
    spacing = math.sqrt(H * W / max(n_points, 1))
    block = int(np.clip(round(0.5 * spacing), 5, 16))
    return block, (16 if block <= 0.6 * spacing else 24)


def knn_densify(
    values: np.ndarray,
    valid: np.ndarray,
    k: int = 3,
    block: int | None = None,
    candidates: int | None = None,
    chunk: int = 32768,
) -> np.ndarray:
    """Exact inverse-distance weighted KNN fill of empty pixels (valid pixels keep their value).

    ``values`` (H, W) holds the (normalised) depth at ``valid`` pixels.  With fewer than ``k`` valid
    pixels all of them are used.  Returns float32 (H, W); all zeros when nothing is valid.
    See :func:`knn_fill` for the parameters.
    """
    valid = np.asarray(valid, dtype=bool)
    ys, xs = np.nonzero(valid)
    values = np.asarray(values, dtype=np.float32)
    return knn_fill(xs, ys, values[ys, xs], valid.shape, k=k, block=block, candidates=candidates, chunk=chunk)


def knn_fill(
    xs: np.ndarray,
    ys: np.ndarray,
    point_values: np.ndarray,
    shape: tuple[int, int],
    k: int = 3,
    block: int | None = None,
    candidates: int | None = None,
    chunk: int = 32768,
) -> np.ndarray:
    """Dense (H, W) float32 map: every pixel gets the inverse-distance weighted mean of the values of its
    ``k`` nearest points (distinct integer pixels ``(xs, ys)``); the points' own pixels keep their value.

    ``block``: side of the square pixel blocks (default from the point density); ``candidates``: how
    many nearest points of each block centre are tested; ``chunk``: pixels processed per step
    (sized for the L2 cache).  Ties between equidistant neighbours are broken towards the point nearer
    the block centre.
    """
    from scipy.spatial import cKDTree

    H, W = int(shape[0]), int(shape[1])
    xs = np.asarray(xs).astype(np.int64, copy=False)
    ys = np.asarray(ys).astype(np.int64, copy=False)
    pvals = np.asarray(point_values, dtype=np.float32)
    n = xs.size
    if n == 0:
        return np.zeros((H, W), np.float32)
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    auto_block, auto_candidates = _auto_block(n, H, W)
    s = auto_block if block is None else block
    candidates = auto_candidates if candidates is None else candidates
    if s < 1 or candidates < 1:
        raise ValueError(f"block and candidates must be >= 1, got {s} and {candidates}")
    k = min(k, n)
    C = min(max(candidates, k + 1), n)
    tree = cKDTree(np.stack([xs, ys], 1).astype(np.float64))
    nby, nbx = -(-H // s), -(-W // s)
    N, P = nby * nbx, s * s
    oy0, ox0 = np.meshgrid(np.arange(nby, dtype=np.int32) * s, np.arange(nbx, dtype=np.int32) * s, indexing="ij")
    ox0, oy0 = ox0.ravel(), oy0.ravel()
    # Any pixel of a block is within `half_diag` of its centre.
    centres = np.stack([ox0, oy0], 1) + (s - 1) / 2.0
    half_diag = (s - 1) / math.sqrt(2.0)
    dc, ic = tree.query(centres, k=C, workers=-1)
    dc, ic = dc.reshape(N, C), ic.reshape(N, C)
    # Every point that can be among the k nearest of a pixel of the block lies within
    # d_k(centre) + 2 * half_diag of the centre; `need` counts them (KD-tree results are sorted).
    # need == C: the C candidates may not suffice; those blocks take per-pixel KD queries.
    need = (dc <= dc[:, k - 1:k] + (2.0 * half_diag + 1e-9)).sum(1)
    if C < n:
        need[need >= C] = C + 1
    order = np.argsort(need, kind="stable")
    need_sorted = need[order]
    edges = np.r_[0, np.flatnonzero(np.diff(need_sorted)) + 1, N]
    blocks = np.empty((N, P), np.float32)  # row: block by * nbx + bx; column: pixel y * s + x of the block
    xs32, ys32 = xs.astype(np.int32), ys.astype(np.int32)
    cb = max(1, chunk // P)
    ws = _Workspace(cb * P, k)
    with np.errstate(divide="ignore", invalid="ignore"):  # a point's own pixel (d = 0) is overwritten below
        for a, e in zip(edges[:-1], edges[1:]):
            m = int(need_sorted[a])
            if m > C:
                b = order[a:e]
                blocks[b] = _fill_by_query(tree, pvals, ox0[b], oy0[b], s, k).T
                continue
            for c in range(a, e, cb):
                b = order[c:min(c + cb, e)]
                cand = ic[b, :m].T  # (m, B)
                blocks[b] = _fill_block_chunk(xs32[cand] - ox0[b], ys32[cand] - oy0[b], pvals[cand], s, k, ws).T
    dense = blocks.reshape(nby, nbx, s, s).transpose(0, 2, 1, 3).reshape(nby * s, nbx * s)[:H, :W]
    dense = np.ascontiguousarray(dense)
    dense[ys, xs] = pvals
    return dense


class _Workspace:
    """Buffers reused across chunks: fresh arrays of this size would each be an mmap + page faults."""

    def __init__(self, size: int, k: int):
        self.size = size
        self.ints = [np.empty(size, np.int32) for _ in range(k + 3)]
        self.floats = [np.empty(size, np.float32) for _ in range(4)]

    def int_buffers(self, shape, dtype):
        if dtype != np.int32:  # wide keys (rare: very distant points) get fresh arrays
            return [np.empty(shape, dtype) for _ in self.ints]
        n = shape[0] * shape[1]
        return [buf[:n].reshape(shape) for buf in self.ints]

    def float_buffers(self, shape):
        n = shape[0] * shape[1]
        return [buf[:n].reshape(shape) for buf in self.floats]


def _fill_block_chunk(rx: np.ndarray, ry: np.ndarray, cvals: np.ndarray, s: int, k: int,
                      ws: _Workspace) -> np.ndarray:
    """IDW of the k nearest of m candidates for B blocks of s x s pixels; (P, B) float32 (a workspace view).

    ``rx, ry`` (m, B) int32: candidate positions relative to each block's origin; ``cvals`` (m, B): their
    values.  Each candidate's integer key ``d^2 << q | (slot * B + column)`` orders candidates by squared
    distance exactly (ties by slot) and indexes its value; a running min/max network keeps the k smallest.
    """
    m, B = rx.shape
    P = s * s
    q = max(1, int(m * B - 1).bit_length())
    # Largest |pixel - candidate| per axis over the block: decides whether int32 keys suffice.
    mx = max(int(rx.max()), (s - 1) - int(rx.min()))
    my = max(int(ry.max()), (s - 1) - int(ry.min()))
    dtype = np.int32 if mx * mx + my * my < (1 << (31 - q)) else np.int64
    offs = np.arange(s, dtype=dtype)[None, :, None]
    tx = offs - rx[:, None, :].astype(dtype, copy=False)  # (m, s, B)
    np.multiply(tx, tx, out=tx)
    tx <<= q
    ty = offs - ry[:, None, :].astype(dtype, copy=False)
    np.multiply(ty, ty, out=ty)
    ty <<= q
    ty += (np.arange(m, dtype=dtype)[:, None] * B + np.arange(B, dtype=dtype)[None, :])[:, None, :]
    free = ws.int_buffers((P, B), dtype)
    best: list[np.ndarray] = []
    for j in range(m):
        x = free.pop()
        np.add(ty[j][:, None, :], tx[j][None, :, :], out=x.reshape(s, s, B))
        for r in range(len(best)):
            if r == k - 1:
                np.minimum(best[r], x, out=best[r])
                free.append(x)
                x = None
                break
            lo = free.pop()
            np.minimum(best[r], x, out=lo)
            np.maximum(best[r], x, out=x)
            free.append(best[r])
            best[r] = lo
        if x is not None:
            best.append(x)
    vflat = cvals.ravel()
    mask = (1 << q) - 1
    tmp = free.pop()
    num, den, w, v = ws.float_buffers((P, B))
    for r, key in enumerate(best):
        np.bitwise_and(key, mask, out=tmp)
        np.take(vflat, tmp, mode="clip", out=v)  # indices are in range: "clip" only skips the checks
        np.right_shift(key, q, out=tmp)
        np.copyto(w, tmp, casting="unsafe")
        np.sqrt(w, out=w)
        np.divide(1.0, w, out=w)
        if r == 0:
            np.multiply(v, w, out=num)
            np.copyto(den, w)
        else:
            np.multiply(v, w, out=v)
            num += v
            den += w
    return np.divide(num, den, out=num)


def _fill_by_query(tree, pvals: np.ndarray, ox: np.ndarray, oy: np.ndarray, s: int, k: int) -> np.ndarray:
    """Per-pixel KD-tree IDW for blocks whose candidate set is not proven sufficient; (P, B) float32."""
    offs = np.arange(s)
    px, py = np.tile(offs, s), np.repeat(offs, s)  # pixel y * s + x
    q = np.stack([ox[None, :] + px[:, None], oy[None, :] + py[:, None]], -1).reshape(-1, 2).astype(np.float64)
    d, i = tree.query(q, k=k, workers=-1)
    d = np.maximum(d.reshape(len(q), k), 1e-6)
    w = 1.0 / d
    res = (w * pvals[i.reshape(len(q), k)]).sum(1) / w.sum(1)
    return res.astype(np.float32).reshape(s * s, len(ox))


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
            valid = valid.copy()
            valid[ys[~finite], xs[~finite]] = False
            ys, xs, pd = ys[finite], xs[finite], pd[finite]
    H, W = d.shape
    if max_depth is not None:
        pd = np.minimum(pd, np.float32(max_depth))
    norm = normalization or normalization_of_values(pd)
    if norm is None:
        msg = "no valid sparse depth in this view: conditioning is constant"
        if on_empty == "raise":
            raise ValueError(msg)
        if on_empty != "warn":
            raise ValueError(f"on_empty must be 'warn' or 'raise', got {on_empty!r}")
        warnings.warn(msg, EmptyConditioningWarning, stacklevel=2)
        zeros = np.zeros((H, W), np.float32)
        return Conditioning(zeros, zeros.copy(), zeros.copy(), valid, Normalization(0.0, 1.0))
    pn = norm.normalize(pd).astype(np.float32, copy=False)
    sparse_n = np.zeros((H, W), np.float32)
    sparse_n[ys, xs] = pn
    dense = knn_fill(xs, ys, pn, (H, W), k=k) if k > 0 else sparse_n.copy()
    dist = distance_map(valid, precise=precise_distance) if use_distance else np.zeros((H, W), np.float32)
    return Conditioning(dense=dense, distance=dist, sparse=sparse_n, valid=valid, normalization=norm)
