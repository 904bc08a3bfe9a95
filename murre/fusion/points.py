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
Streaming: only the reference view and a small LRU cache of neighbour depth maps are in memory, and the
points go straight to disk (:class:`murre.fusion.ply.PointStreamWriter`).

Voxel downsampling (``voxel_size``; the reconstruction passes the TSDF voxel unless ``keep_all``): the
points are merged per voxel (mean position and colour) as they stream in, so the cloud has the mesh's
resolution instead of one point per consistent pixel (a 6 MP view gives millions).
"""
from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from murre.fusion.ply import PointStreamWriter
from murre.fusion.views import FusionView
from murre.scene import SceneError

__all__ = ["PointFusionOptions", "FusedPoints", "fuse_points", "neighbors_from_point_ids", "neighbors_by_distance",
           "consistency_counts", "VoxelMerge"]


@dataclass
class PointFusionOptions:
    num_neighbors: int = 8  # views tested per reference view
    min_consistent: int = 2  # keep a pixel that at least this many neighbours agree with
    max_reprojection_px: float = 1.0
    max_relative_depth: float = 0.01
    depth_max: float | None = None  # scene units; None: depth_max_factor x scene diagonal
    depth_max_factor: float = 1.0
    stride: int = 1  # every stride-th pixel (both axes) of a reference view
    average: bool = True
    cache_size: int = 16  # neighbour depth maps held at once
    keep_all: bool = False  # false: one point per voxel (mean), at voxel_size
    voxel_size: float | None = None  # scene units; None: the TSDF voxel

    def validate(self) -> None:
        if self.num_neighbors < 1:
            raise ValueError(f"points num_neighbors must be >= 1, got {self.num_neighbors}")
        if self.min_consistent < 0:
            raise ValueError(f"points min_consistent must be >= 0, got {self.min_consistent}")
        if self.stride < 1:
            raise ValueError(f"points stride must be >= 1, got {self.stride}")
        if self.cache_size < 1:
            raise ValueError(f"points cache_size must be >= 1, got {self.cache_size}")
        for name in ("max_reprojection_px", "max_relative_depth", "depth_max_factor"):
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


class VoxelMerge:
    """Running per-voxel means of streamed points and colours (``add`` in any order; ``result`` sorted by
    voxel, so the output does not depend on how the points were batched)."""

    def __init__(self, voxel_size: float, buffer: int = 1 << 21):
        if not voxel_size > 0:
            raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
        self.voxel = float(voxel_size)
        self.keys = np.zeros((0, 3), np.int64)
        self.sums = np.zeros((0, 6), np.float64)
        self.count = np.zeros(0, np.float64)
        self.added = 0
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []
        self._n_pending = 0
        self._buffer = int(buffer)

    def add(self, points: np.ndarray, colors: np.ndarray) -> None:
        P = np.asarray(points, np.float64).reshape(-1, 3)
        if len(P) == 0:
            return
        self._pending.append((P, np.asarray(colors, np.float64).reshape(-1, 3)))
        self._n_pending += len(P)
        self.added += len(P)
        if self._n_pending >= max(self._buffer, len(self.keys)):
            self._merge()

    def _merge(self) -> None:
        if not self._pending:
            return
        P = np.concatenate([p for p, _ in self._pending])
        C = np.concatenate([c for _, c in self._pending])
        self._pending, self._n_pending = [], 0
        keys = np.concatenate([self.keys, np.floor(P / self.voxel).astype(np.int64)])
        vals = np.concatenate([self.sums, np.concatenate([P, C], 1)])
        cnt = np.concatenate([self.count, np.ones(len(P))])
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
        self.keys = uk
        self.sums = np.stack([np.bincount(inv, weights=vals[:, j], minlength=len(uk)) for j in range(6)], 1)
        self.count = np.bincount(inv, weights=cnt, minlength=len(uk))

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """(points (M, 3), colours (M, 3)): one per occupied voxel, the mean of its points."""
        self._merge()
        mean = self.sums / np.maximum(self.count, 1)[:, None]
        return mean[:, :3], mean[:, 3:]


def fuse_points(views: Sequence[FusionView], out_path: Path | str, options: PointFusionOptions | None = None,
                neighbors: Mapping[str, Sequence[str]] | None = None, scene_diagonal: float | None = None,
                log: Callable[[str], None] = print, progress: bool = True,
                voxel_size: float | None = None) -> FusedPoints:
    """Fuse the views into a coloured point cloud written to ``out_path`` (binary PLY, atomically).

    ``voxel_size``: merge the points per voxel of that size (see the module docstring); None: every
    consistent pixel is a point."""
    from tqdm.auto import tqdm


    opt = options or PointFusionOptions()
    opt.validate()
    if not views:
        raise SceneError("point fusion: no views to fuse")
    t0 = time.perf_counter()
    if opt.depth_max is not None:
        depth_max = float(opt.depth_max)
    elif scene_diagonal is not None:
        depth_max = opt.depth_max_factor * float(scene_diagonal)
    else:
        depth_max = np.inf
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

    total_px = kept = 0
    merge = VoxelMerge(voxel_size) if voxel_size else None
    with PointStreamWriter(out_path, colors=True) as writer:
        for ref in tqdm(views, desc="point fusion", unit="view", disable=not progress, leave=False):
            D = ref.load_depth(log)
            h, w = D.shape
            mask = (D > 0) & (D <= depth_max)
            if opt.stride > 1:
                sub = np.zeros_like(mask)
                sub[::opt.stride, ::opt.stride] = True
                mask &= sub
            rows, cols = np.nonzero(mask)
            total_px += len(rows)
            if len(rows) == 0:
                continue
            names = [n for n in nb.get(ref.name, []) if n in by_name and n != ref.name][:opt.num_neighbors]
            neigh = [(by_name[n], depth_of(n)) for n in names]
            X, count, acc = consistency_counts(ref, D, rows, cols, neigh, opt, depth_max)
            keep = count >= opt.min_consistent
            if not keep.any():
                continue
            P = acc[keep] / (count[keep] + 1)[:, None] if opt.average else X[keep]
            color = ref.load_color(w, h)
            C = color[rows[keep], cols[keep]] if color is not None else np.full((int(keep.sum()), 3), 0.5)
            if merge is not None:
                merge.add(P, C)
            else:
                writer.add(P, C)
            kept += int(keep.sum())
        written = kept
        if merge is not None:
            P, C = merge.result()
            writer.add(P, C)
            written = len(P)
    stats = {"method": "points", "views": len(views), "pixels": int(total_px), "consistent": int(kept),
             "points": int(written), "voxel_size": voxel_size, "kept_fraction": kept / max(total_px, 1),
             "depth_max": depth_max, "seconds": time.perf_counter() - t0, "options": asdict(opt)}
    log(f"[fusion] points: {kept} of {total_px} pixels consistent in >= {opt.min_consistent} views "
        f"({100 * stats['kept_fraction']:.1f} %) in {stats['seconds']:.1f} s")
    if merge is not None:
        log(f"[fusion] points voxel-downsampled to {voxel_size:.4g} (the TSDF voxel unless points.voxel_size is "
            f"set): {kept} -> {written} points (points.keep_all=true keeps every consistent pixel)")
    return FusedPoints(Path(out_path), written, stats)
