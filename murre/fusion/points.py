"""Point-cloud fusion with a cross-view geometric consistency check (the paper's DTU route, after Fusibile /
MVSNet's fusion).

For every reference view ``i`` and each of its pixels with depth: back-project to a 3D point ``X``; for
each neighbour view ``j`` project ``X`` into ``j``, read ``j``'s depth at that pixel, back-project it and
project that point back into ``i``.  The neighbour agrees when the round trip lands within
``max_reprojection_px`` of the pixel and its depth in ``i`` differs by less than ``max_relative_depth``.
A pixel is kept when at least ``min_consistent`` neighbours agree; the fused point is the mean of ``X``
and the agreeing neighbours' points (``average``), coloured from the reference image.

Neighbours: the views sharing most SfM points with ``i`` (``neighbors`` mapping, see
:func:`neighbors_from_point_ids`), else the nearest camera centres among views looking the same way.
Streaming: only the reference view and a small LRU cache of neighbour depth maps are in memory; the
points are summed per voxel as they come (:class:`VoxelMerge`) or, with ``keep_all``, go straight to disk
(:class:`murre.fusion.ply.PointStreamWriter`).

At the output's resolution (the default when there is an output voxel, ``voxel_size``; the reconstruction
passes the TSDF voxel): the cloud has one point per voxel (the mean position and colour of the consistent
pixels in it), so checking every pixel of a 6 MP view is mostly work thrown away (30.7 M pixels checked
for 98,643 points on 11 views of 3072x2048).  Per reference view:

1. *Tiles at the voxel's footprint.*  A pixel at depth ``d`` sees a voxel ``voxel f / d`` pixels wide.  The
   depth map is cut into a quadtree of square tiles, each as large as possible (a power of two) but no
   wider than ``voxel f / (d samples_per_voxel)`` for every pixel in it, and without pixels lacking depth
   (those tiles are split down to single pixels).  A tile's corner pixel is checked and stands for the
   tile's pixels (its weight in the voxel mean): about ``samples_per_voxel^2`` checks per voxel and view.
2. *Refinement where it is undecided.*  Consistency flickers pixel by pixel where a neighbour agrees
   just about (the round trip quantises to the neighbour's pixels), and many voxels of the full-resolution
   cloud hold only a few consistent pixels.  So every pixel of a tile is checked (weight 1 each) when its
   corner is *nearly* consistent: at least ``min_consistent`` neighbours agree within the looser bounds
   ``max_reprojection_px + refine_margin`` px and ``max_relative_depth x (1 + refine_margin)``.

The check is the full-resolution one (the neighbours' depth maps are read at full size), in float32 with
the two projections folded into one 3x3 map per neighbour; pixels are processed in chunks, neighbour by
neighbour.  Measured on 11 views of 3072x2048 (KNN baseline depth, docs/measurements/fusion.md): 30 % of
the pixels checked, a Chamfer distance of 0.039 voxel to the full-resolution cloud and 3.0 % fewer points.
Depth that agrees almost everywhere gains less: most tiles are then refined.

``keep_all`` (and no voxel at all): every pixel (every ``stride``-th) is checked and every consistent pixel
is a point, streamed to disk as it comes: the behaviour before the output-resolution check, byte for byte.
"""
from __future__ import annotations

import os
import time
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from murre.fusion.ply import PointStreamWriter
from murre.fusion.views import Bounds, FusionView, default_depth_max
from murre.scene import SceneError

__all__ = ["PointFusionOptions", "FusedPoints", "fuse_points", "neighbors_from_point_ids", "neighbors_by_distance",
           "consistency_counts", "check_pixels", "VoxelMerge", "voxel_tiles"]


@dataclass
class PointFusionOptions:
    num_neighbors: int = 8  # views tested per reference view
    min_consistent: int = 2  # keep a pixel that at least this many neighbours agree with
    max_reprojection_px: float = 1.0
    max_relative_depth: float = 0.01
    depth_max: float | None = None  # scene units; None: depth_max_factor x murre.fusion.views.default_depth_max
    depth_max_factor: float = 1.0
    stride: int = 1  # every stride-th pixel (both axes) of a reference view
    average: bool = True
    cache_size: int = 16  # neighbour depth maps held at once
    keep_all: bool = False  # true: check every pixel, one point per consistent pixel (no voxel merge)
    voxel_size: float | None = None  # scene units; None: the TSDF voxel
    samples_per_voxel: float = 1.0  # output-resolution check: tile corners per voxel width (module docstring)
    refine_margin: float = 1.0  # ... every pixel of a tile whose corner agrees within these looser bounds
    chunk: int = 1 << 16  # output-resolution check: pixels per chunk (bounds the temporaries)
    threads: int = 0  # ... chunks checked in parallel by this many threads (0: every CPU this process may use)

    def validate(self) -> None:
        if self.num_neighbors < 1:
            raise ValueError(f"points num_neighbors must be >= 1, got {self.num_neighbors}")
        if self.min_consistent < 0:
            raise ValueError(f"points min_consistent must be >= 0, got {self.min_consistent}")
        if self.stride < 1:
            raise ValueError(f"points stride must be >= 1, got {self.stride}")
        if self.cache_size < 1:
            raise ValueError(f"points cache_size must be >= 1, got {self.cache_size}")
        if not isinstance(self.keep_all, bool):
            raise ValueError(f"points keep_all must be true or false, got {self.keep_all!r}")
        if self.keep_all and self.voxel_size is not None:
            raise ValueError(f"points voxel_size={self.voxel_size!r} has no effect with keep_all=true (every consistent "
                             f"pixel is a point); set one of them")
        if self.chunk < 1:
            raise ValueError(f"points chunk must be >= 1, got {self.chunk}")
        if self.threads < 0:
            raise ValueError(f"points threads must be >= 0 (0: every CPU), got {self.threads}")
        if not (self.refine_margin >= 0 and np.isfinite(self.refine_margin)):
            raise ValueError(f"points refine_margin must be a number >= 0, got {self.refine_margin!r}")
        for name in ("max_reprojection_px", "max_relative_depth", "depth_max_factor", "samples_per_voxel"):
            v = getattr(self, name)
            if not (v > 0 and np.isfinite(v)):
                raise ValueError(f"points {name} must be a positive number, got {v!r}")
        for name in ("depth_max", "voxel_size"):
            v = getattr(self, name)
            if v is not None and not (v > 0 and np.isfinite(v)):
                raise ValueError(f"points {name} must be a positive number or null, got {v!r}")


@dataclass
class FusedPoints:
    path: Path
    count: int
    stats: dict = field(default_factory=dict)


def neighbors_from_point_ids(point_ids: Mapping[str, np.ndarray], k: int) -> dict[str, list[str]]:
    """For each view, the ``k`` views sharing most SfM points with it (ties by name)."""
    names = sorted(point_ids)
    index = {n: i for i, n in enumerate(names)}
    pid, vid = [], []
    for n in names:
        ids = np.unique(np.asarray(point_ids[n], np.int64))
        pid.append(ids)
        vid.append(np.full(len(ids), index[n], np.int64))
    if not pid:
        return {}
    pid, vid = np.concatenate(pid), np.concatenate(vid)
    order = np.argsort(pid, kind="stable")
    pid, vid = pid[order], vid[order]
    from scipy.sparse import coo_matrix

    _, point_idx = np.unique(pid, return_inverse=True)
    A = coo_matrix((np.ones(len(vid), np.float32), (vid, point_idx)), shape=(len(names), point_idx.max() + 1 if len(point_idx) else 0)).tocsr()
    S = (A @ A.T).toarray()
    np.fill_diagonal(S, 0)
    out = {}
    for i, n in enumerate(names):
        cand = [j for j in np.lexsort((np.arange(len(names)), -S[i])) if S[i, j] > 0][:k]
        out[n] = [names[j] for j in cand]
    return out


def neighbors_by_distance(views: Sequence[FusionView], k: int, max_angle_deg: float = 75.0) -> dict[str, list[str]]:
    """Nearest camera centres among the views whose optical axes are within ``max_angle_deg``."""
    C = np.array([v.center for v in views])
    Z = np.array([v.cam_from_world[2, :3] for v in views])  # optical axes in world
    out = {}
    cos_max = np.cos(np.radians(max_angle_deg))
    for i, v in enumerate(views):
        d = np.linalg.norm(C - C[i], axis=1)
        ok = (Z @ Z[i] >= cos_max)
        ok[i] = False
        cand = np.nonzero(ok)[0]
        out[v.name] = [views[j].name for j in cand[np.argsort(d[cand], kind="stable")][:k]]
    return out


def _backproject(K: np.ndarray, T: np.ndarray, cols: np.ndarray, rows: np.ndarray, d: np.ndarray) -> np.ndarray:
    """World points of pixels (col, row) (centres at +0.5, COLMAP convention) with depth d."""
    x = ((cols + 0.5) - K[0, 2]) / K[0, 0]
    y = ((rows + 0.5) - K[1, 2]) / K[1, 1]
    Xc = np.stack([x * d, y * d, d], 1)
    R, t = T[:, :3], T[:, 3]
    return (Xc - t) @ R  # R^T (Xc - t)


def _project(K: np.ndarray, T: np.ndarray, X: np.ndarray):
    Xc = X @ T[:, :3].T + T[:, 3]
    z = Xc[:, 2]
    zs = np.where(z > 0, z, 1.0)
    return Xc[:, 0] / zs * K[0, 0] + K[0, 2], Xc[:, 1] / zs * K[1, 1] + K[1, 2], z


def consistency_counts(ref: FusionView, ref_depth: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                       neighbours: Sequence[tuple[FusionView, np.ndarray]], options: PointFusionOptions,
                       depth_max: float):
    """(X (N, 3) reference points, count (N,) agreeing neighbours, sum (N, 3) of agreeing points incl. X)."""
    h, w = ref_depth.shape
    Ki, Ti = ref.K_at(w, h), ref.cam_from_world
    d = ref_depth[rows, cols].astype(np.float64)
    X = _backproject(Ki, Ti, cols, rows, d)
    count = np.zeros(len(X), np.int32)
    acc = X.copy()
    for view, Dj in neighbours:
        hj, wj = Dj.shape
        Kj, Tj = view.K_at(wj, hj), view.cam_from_world
        u, v, z = _project(Kj, Tj, X)
        cj, rj = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
        ok = (z > 0) & (cj >= 0) & (cj < wj) & (rj >= 0) & (rj < hj)
        idx = np.nonzero(ok)[0]
        dj = Dj[rj[idx], cj[idx]].astype(np.float64)
        good = (dj > 0) & (dj <= depth_max)
        idx, dj = idx[good], dj[good]
        if len(idx) == 0:
            continue
        Xj = _backproject(Kj, Tj, cj[idx], rj[idx], dj)
        ui, vi, zi = _project(Ki, Ti, Xj)
        err = np.hypot(ui - (cols[idx] + 0.5), vi - (rows[idx] + 0.5))
        rel = np.abs(zi - d[idx]) / d[idx]
        agree = (zi > 0) & (err <= options.max_reprojection_px) & (rel <= options.max_relative_depth)
        a = idx[agree]
        count[a] += 1
        acc[a] += Xj[agree]
    return X, count, acc


def _sum_per_key(keys: np.ndarray, vals: np.ndarray, cnt: np.ndarray):
    """(unique keys sorted, per-key sums of vals (M, 6), per-key sums of cnt) of (N, 3) int64 keys."""
    lo = keys.min(0)
    span = keys.max(0) - lo
    if (span < (1 << 21)).all():  # one int64 per voxel: a much faster unique than rows
        k = keys - lo
        packed = (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]
        up, inv = np.unique(packed, return_inverse=True)
        m = (1 << 21) - 1
        uk = np.stack([up >> 42, (up >> 21) & m, up & m], 1) + lo
    else:
        uk, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    sums = np.stack([np.bincount(inv, weights=vals[:, j], minlength=len(uk)) for j in range(vals.shape[1])], 1)
    return uk, sums, np.bincount(inv, weights=cnt, minlength=len(uk))


class VoxelMerge:
    """Running per-voxel means of streamed points and colours (``add`` in any order; ``result`` sorted by
    voxel, so the output does not depend on how the points were batched, up to float rounding).  Each
    batch is summed per voxel as it arrives (a view's points fall in far fewer voxels), and the batches'
    sums are merged once they hold ``max(buffer, voxels so far)`` entries: memory and merge work follow
    the voxels, not the points or the views."""

    def __init__(self, voxel_size: float, buffer: int = 1 << 21):
        if not voxel_size > 0:
            raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
        self.voxel = float(voxel_size)
        self.keys = np.zeros((0, 3), np.int64)
        self.sums = np.zeros((0, 6), np.float64)
        self.count = np.zeros(0, np.float64)
        self.added = 0
        self._pending: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (keys, weighted sums, weights)
        self._n_pending = 0
        self._buffer = int(buffer)

    def add(self, points: np.ndarray, colors: np.ndarray, weights: np.ndarray | None = None) -> None:
        """``weights`` (N,): what each point counts for in its voxel's mean (None: 1 each)."""
        P = np.asarray(points, np.float64).reshape(-1, 3)
        if len(P) == 0:
            return
        C = np.asarray(colors, np.float64).reshape(-1, 3)
        W = np.ones(len(P)) if weights is None else np.asarray(weights, np.float64).reshape(-1)
        if len(W) != len(P) or len(C) != len(P):
            raise ValueError(f"VoxelMerge: {len(P)} points, {len(C)} colours, {len(W)} weights")
        self.added += len(P)
        vals = np.concatenate([P, C], 1)
        if weights is not None:
            vals *= W[:, None]
        entry = _sum_per_key(np.floor(P / self.voxel).astype(np.int64), vals, W)
        self._pending.append(entry)
        self._n_pending += len(entry[0])
        if self._n_pending >= max(self._buffer, len(self.keys)):
            self._merge()

    def _merge(self) -> None:
        if not self._pending:
            return
        keys = np.concatenate([self.keys] + [k for k, _, _ in self._pending])
        vals = np.concatenate([self.sums] + [v for _, v, _ in self._pending])
        cnt = np.concatenate([self.count] + [c for _, _, c in self._pending])
        self._pending, self._n_pending = [], 0
        self.keys, self.sums, self.count = _sum_per_key(keys, vals, cnt)

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """(points (M, 3), colours (M, 3)): one per occupied voxel, the mean of its points."""
        self._merge()
        mean = self.sums / np.maximum(self.count, 1)[:, None]
        return mean[:, :3], mean[:, 3:]


def voxel_tiles(depth: np.ndarray, valid: np.ndarray, K: np.ndarray, voxel: float, samples_per_voxel: float,
                max_size: int = 1024) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The quadtree tiles of one depth map at the voxel's footprint (module docstring, step 1):
    ``(rows, cols, sizes)`` of their corner pixels, finest tiles first, each in row-major order.

    A tile of side ``s`` (a power of two, at most ``max_size``) is a leaf when every pixel in it has depth
    and allows ``s <= voxel f / (d samples_per_voxel)``, and its parent does not; a pixel without depth is
    in no tile.  The tiles partition the pixels with depth."""
    h, w = depth.shape
    if not valid.any():
        z = np.zeros(0, np.int64)
        return z, z, z
    f = 0.5 * (float(K[0, 0]) + float(K[1, 1]))
    allow = np.zeros(depth.shape, np.float32)  # the widest tile each pixel allows (0: no depth)
    allow[valid] = voxel * f / (samples_per_voxel * depth[valid])
    top = 0
    widest = float(allow.max())
    while (2 << top) <= min(max_size, max(h, w)) and (2 << top) <= widest:
        top += 1
    S = 1 << top
    H, W = -(-h // S) * S, -(-w // S) * S
    amin = np.zeros((H, W), np.float32)
    amin[:h, :w] = allow
    ok = [valid if (H, W) == (h, w) else np.pad(valid, ((0, H - h), (0, W - w)))]
    for k in range(1, top + 1):  # min over each 2x2 block: the narrowest pixel decides
        amin = np.minimum(np.minimum(amin[0::2, 0::2], amin[1::2, 0::2]), np.minimum(amin[0::2, 1::2], amin[1::2, 1::2]))
        ok.append(amin >= (1 << k))
    rows, cols, sizes = [], [], []
    for k in range(top + 1):
        leaf = ok[k]
        if k < top:  # a child of a leaf is not a leaf
            leaf = leaf & ~np.repeat(np.repeat(ok[k + 1], 2, 0), 2, 1)
        r, c = np.nonzero(leaf)
        rows.append(r << k)
        cols.append(c << k)
        sizes.append(np.full(len(r), 1 << k, np.int64))
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(sizes)


def _tile_pixels(rows: np.ndarray, cols: np.ndarray, sizes: np.ndarray):
    """(rows, cols) of every pixel of the tiles but their corners (row-major within each tile)."""
    out_r, out_c = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    for s in np.unique(sizes):
        if s == 1:
            continue
        sel = np.flatnonzero(sizes == s)
        dr, dc = np.divmod(np.arange(1, s * s), s)
        out_r.append((rows[sel][:, None] + dr[None]).ravel())
        out_c.append((cols[sel][:, None] + dc[None]).ravel())
    return np.concatenate(out_r), np.concatenate(out_c)


def check_pixels(ref: FusionView, ref_depth: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                 neighbours: Sequence[tuple[FusionView, np.ndarray]], options: PointFusionOptions, depth_max: float,
                 bounds: bool = False):
    """The consistency check of :func:`consistency_counts` in float32, chunked: ``(P (N, 3) world points,
    count (N,), loose (N,))``.  ``P`` is the fused point (the mean of the pixel's point and the agreeing
    neighbours' points with ``options.average``); with ``bounds``, ``loose`` counts the neighbours that
    agree within the refinement's looser bounds (module docstring; else None)."""
    f4 = np.float32
    h, w = ref_depth.shape
    Ki, Ti = ref.K_at(w, h), ref.cam_from_world
    n = len(rows)
    P = np.empty((n, 3), np.float64)
    count = np.zeros(n, np.int32)
    loose = np.zeros(n, np.int32) if bounds else None
    err_max, rel_max = options.max_reprojection_px, options.max_relative_depth
    err_loose, rel_loose = err_max + options.refine_margin, rel_max * (1.0 + options.refine_margin)
    maps = []  # per neighbour: camera i -> pixels of j (H, e), pixels of j -> camera i (G, g)
    Ri, ti = Ti[:, :3], Ti[:, 3]
    Kii = np.linalg.inv(Ki)
    for view, Dj in neighbours:
        hj, wj = Dj.shape
        Kj, Tj = view.K_at(wj, hj), view.cam_from_world
        A = Tj[:, :3] @ Ri.T
        b = Tj[:, 3] - A @ ti
        G = A.T @ np.linalg.inv(Kj)
        maps.append((Dj, wj, hj, (Kj @ A @ Kii).astype(f4), (Kj @ b).astype(f4), G.astype(f4), (-A.T @ b).astype(f4)))
    fx, fy, cx, cy = (f4(Ki[0, 0]), f4(Ki[1, 1]), f4(Ki[0, 2]), f4(Ki[1, 2]))

    def run(s: int) -> None:  # one chunk; chunks write disjoint slices (threads: numpy releases the GIL)
        r, c = rows[s:s + options.chunk], cols[s:s + options.chunk]
        d = ref_depth[r, c].astype(f4)
        pc, pr = c.astype(f4) + f4(0.5), r.astype(f4) + f4(0.5)
        hom = np.stack([pc * d, pr * d, d], 1)  # homogeneous pixel x depth of the reference view
        cnt = np.zeros(len(r), np.int32)
        lo = np.zeros(len(r), np.int32) if bounds else None
        acc = hom @ Kii.T.astype(f4)  # the pixel's point in camera i
        for Dj, wj, hj, H, e, G, g in maps:
            uvw = hom @ H.T + e
            z = uvw[:, 2]
            zs = np.where(z > 0, z, f4(1))
            u, v = uvw[:, 0] / zs, uvw[:, 1] / zs
            idx = np.flatnonzero((z > 0) & (u >= 0) & (u < wj) & (v >= 0) & (v < hj))
            cj, rj = u[idx].astype(np.int64), v[idx].astype(np.int64)  # floor (u, v >= 0)
            dj = Dj[rj, cj]
            good = (dj > 0) & (dj <= depth_max)
            idx, cj, rj, dj = idx[good], cj[good], rj[good], dj[good]
            if len(idx) == 0:
                continue
            hj_ = np.stack([(cj.astype(f4) + f4(0.5)) * dj, (rj.astype(f4) + f4(0.5)) * dj, dj], 1)
            Xj = hj_ @ G.T + g  # the neighbour's point in camera i
            zi = Xj[:, 2]
            zsi = np.where(zi > 0, zi, f4(1))
            err2 = (Xj[:, 0] / zsi * fx + cx - pc[idx]) ** 2 + (Xj[:, 1] / zsi * fy + cy - pr[idx]) ** 2
            rel = np.abs(zi - d[idx]) / d[idx]
            front = zi > 0
            agree = front & (err2 <= f4(err_max * err_max)) & (rel <= f4(rel_max))
            a = idx[agree]
            cnt[a] += 1
            acc[a] += Xj[agree]
            if bounds:
                lo[idx[front & (err2 <= f4(err_loose * err_loose)) & (rel <= f4(rel_loose))]] += 1
        X = (acc / (cnt + 1)[:, None]) if options.average else hom @ Kii.T.astype(f4)
        P[s:s + len(r)] = (X.astype(np.float64) - ti) @ Ri  # R^T (X - t)
        count[s:s + len(r)] = cnt
        if bounds:
            loose[s:s + len(r)] = lo

    starts = range(0, n, options.chunk)
    threads = min(_threads(options.threads), len(starts))
    if threads <= 1:
        for s in starts:
            run(s)
    else:

        with ThreadPoolExecutor(threads) as pool:
            list(pool.map(run, starts))
    return P, count, loose


def _threads(n: int) -> int:
    """``n`` threads, or (0) the CPUs this process may use."""
    if n > 0:
        return n
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def _view_at_voxel(ref: FusionView, D: np.ndarray, valid: np.ndarray, neighbours, opt: PointFusionOptions,
                   depth_max: float, voxel: float):
    """The output-resolution check of one reference view: (rows, cols, P, weights, checked) of its
    consistent pixels, weights in pixels of the depth map (module docstring)."""
    st, m = opt.stride, opt.min_consistent
    Ds, Vs = (D, valid) if st == 1 else (D[::st, ::st], valid[::st, ::st])
    h, w = D.shape
    K = ref.K_at(w, h)
    tr, tc, size = voxel_tiles(Ds, Vs, K * np.array([[1 / st], [1 / st], [1]]), voxel, opt.samples_per_voxel)
    P, count, loose = check_pixels(ref, D, tr * st, tc * st, neighbours, opt, depth_max, bounds=True)
    keep = count >= m
    undecided = (size > 1) & (loose >= m)  # every pixel of the tile checked
    weight = (size * st) ** 2.0
    weight[undecided] = st * st
    ur, uc = _tile_pixels(tr[undecided], tc[undecided], size[undecided])
    P2, count2, _ = check_pixels(ref, D, ur * st, uc * st, neighbours, opt, depth_max)
    k2 = count2 >= m
    return (np.concatenate([tr[keep], ur[k2]]) * st, np.concatenate([tc[keep], uc[k2]]) * st,
            np.concatenate([P[keep], P2[k2]]),
            np.concatenate([weight[keep], np.full(int(k2.sum()), float(st * st))]), len(tr) + len(ur))


def fuse_points(views: Sequence[FusionView], out_path: Path | str, options: PointFusionOptions | None = None,
                neighbors: Mapping[str, Sequence[str]] | None = None,
                log: Callable[[str], None] = print, progress: bool = True,
                voxel_size: float | None = None, bounds: Bounds | None = None) -> FusedPoints:
    """Fuse the views into a coloured point cloud written to ``out_path`` (binary PLY, atomically).

    The output voxel is ``options.voxel_size``, else ``voxel_size`` (the reconstruction passes the TSDF's):
    with one, the check runs at the output's resolution and the points are merged per voxel (see the module
    docstring); with ``options.keep_all`` or without a voxel, every pixel is checked and every consistent
    pixel is a point.  Depth beyond ``options.depth_max`` is ignored; left unset, the cut-off is
    :func:`murre.fusion.views.default_depth_max` of ``bounds`` (no cut-off without bounds)."""
    from tqdm.auto import tqdm

    opt = options or PointFusionOptions()
    opt.validate()
    if not views:
        raise SceneError("point fusion: no views to fuse")
    if voxel_size is not None and not (voxel_size > 0 and np.isfinite(voxel_size)):
        raise ValueError(f"point fusion voxel_size must be a positive number or None, got {voxel_size!r}")
    t0 = time.perf_counter()
    if opt.depth_max is not None:
        depth_max = float(opt.depth_max)
    elif bounds is not None:
        depth_max = default_depth_max(views, bounds, opt.depth_max_factor)
    else:
        depth_max = np.inf
    voxel = None if opt.keep_all else (opt.voxel_size if opt.voxel_size is not None else voxel_size)
    by_name = {v.name: v for v in views}
    nb = neighbors_by_distance(views, opt.num_neighbors) if neighbors is None else neighbors
    cache: OrderedDict[str, np.ndarray] = OrderedDict()

    def depth_of(name: str) -> np.ndarray:
        if name in cache:
            cache.move_to_end(name)
            return cache[name]
        d = by_name[name].load_depth()
        cache[name] = d
        while len(cache) > opt.cache_size:
            cache.popitem(last=False)
        return d

    total_px = checked = kept = 0
    merge = VoxelMerge(voxel) if voxel is not None else None
    with PointStreamWriter(out_path, colors=True) as writer:
        for ref in tqdm(views, desc="point fusion", unit="view", disable=not progress, leave=False):
            D = ref.load_depth(log)
            h, w = D.shape
            mask = (D > 0) & (D <= depth_max)
            names = [n for n in nb.get(ref.name, []) if n in by_name and n != ref.name][:opt.num_neighbors]
            if merge is not None:  # at the output's resolution
                total_px += int(np.count_nonzero(mask[::opt.stride, ::opt.stride]))
                if not mask.any():
                    continue
                neigh = [(by_name[n], depth_of(n)) for n in names]
                rows, cols, P, weights, n_checked = _view_at_voxel(ref, D, mask, neigh, opt, depth_max, voxel)
                checked += n_checked
                if len(rows) == 0:
                    continue
                C = ref.colors_at(rows, cols, w, h)
                merge.add(P, C if C is not None else np.full((len(rows), 3), 0.5), weights)
                kept += len(rows)
                continue
            if opt.stride > 1:
                sub = np.zeros_like(mask)
                sub[::opt.stride, ::opt.stride] = True
                mask &= sub
            rows, cols = np.nonzero(mask)
            total_px += len(rows)
            checked += len(rows)
            if len(rows) == 0:
                continue
            neigh = [(by_name[n], depth_of(n)) for n in names]
            X, count, acc = consistency_counts(ref, D, rows, cols, neigh, opt, depth_max)
            keep = count >= opt.min_consistent
            if not keep.any():
                continue
            P = acc[keep] / (count[keep] + 1)[:, None] if opt.average else X[keep]
            color = ref.load_color(w, h)
            C = color[rows[keep], cols[keep]] if color is not None else np.full((int(keep.sum()), 3), 0.5)
            writer.add(P, C)
            kept += int(keep.sum())
        written = kept
        if merge is not None:
            P, C = merge.result()
            writer.add(P, C)
            written = len(P)
    stats = {"method": "points", "views": len(views), "pixels": int(total_px), "checked": int(checked),
             "consistent": int(kept), "points": int(written), "voxel_size": voxel,
             "kept_fraction": kept / max(checked, 1), "depth_max": depth_max,
             "seconds": time.perf_counter() - t0, "options": asdict(opt)}
    if merge is None:
        log(f"[fusion] points: {kept} of {total_px} pixels consistent in >= {opt.min_consistent} views "
            f"({100 * stats['kept_fraction']:.1f} %) in {stats['seconds']:.1f} s")
    else:
        log(f"[fusion] points at the output voxel {voxel:.4g} (the TSDF voxel unless points.voxel_size is set): "
            f"{checked} of {total_px} pixels checked, {kept} consistent in >= {opt.min_consistent} views "
            f"({100 * stats['kept_fraction']:.1f} %) -> {written} points in "
            f"{stats['seconds']:.1f} s (points.keep_all=true checks every pixel and keeps every consistent one)")
    return FusedPoints(Path(out_path), written, stats)
