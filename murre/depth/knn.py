"""Exact, vectorised inverse-distance weighted KNN fill of the empty pixels of a sparse map (the
densification of :mod:`murre.depth.conditioning`, method.md section 4).

Pixels are processed in square blocks of s px, grouped 2 x 2 into cells.  Each cell gathers the points of the cells around it into a
pool; for each block the pool is sorted by distance to the block centre c, and every point that can
be among the k nearest of a pixel of the block lies within ``d_k(c) + block diameter`` of c.  When
that radius stays inside the pool's cells the pool's first m points provably hold the k nearest of
every pixel of the block (:func:`_grid_candidates`; blocks it cannot settle take a KD-tree query of
their centre, and failing that per-pixel queries).  Blocks are grouped by m and their pixels processed
a cache-sized chunk at a time: each candidate's integer key (squared distance, then its slot) comes
from two separable tables, a min/max network keeps the k smallest keys, and the keys' low bits index
the candidates' values.  ``scripts/bench_conditioning.py`` measures it against the release's per-pixel query.
"""
from __future__ import annotations

import math

import numpy as np

#: KNN densification neighbours: the released checkpoint's k (method.md section 4), the one default of
#: ``knn_k`` (murre.depth.conditioning re-exports it)
DEFAULT_KNN_K = 3

__all__ = ["knn_densify", "knn_fill", "knn_densify_reference", "DEFAULT_KNN_K"]


def _points_of(valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ys, xs = np.nonzero(valid)
    return xs, ys


def knn_densify_reference(values: np.ndarray, valid: np.ndarray, k: int = DEFAULT_KNN_K) -> np.ndarray:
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
    blocks of half the mean point spacing, but at least 6 px, and no more than the spacing itself when
    points are dense (cell pools stay small), 2 to 16 px; more candidates for the KD-tree search when
    blocks are large relative to the spacing."""
    spacing = math.sqrt(H * W / max(n_points, 1))
    block = int(np.clip(round(min(spacing, max(6.0, 0.5 * spacing))), 2, 16))
    return block, (16 if block <= 0.6 * spacing else 24)


def knn_densify(
    values: np.ndarray,
    valid: np.ndarray,
    k: int = DEFAULT_KNN_K,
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
    k: int = DEFAULT_KNN_K,
    block: int | None = None,
    candidates: int | None = None,
    chunk: int = 32768,
) -> np.ndarray:
    """Dense (H, W) float32 map: every pixel gets the inverse-distance weighted mean of the values of its
    ``k`` nearest points (distinct integer pixels ``(xs, ys)``); the points' own pixels keep their value.

    ``block``: side of the square pixel blocks (default from the point density); ``candidates``: how
    many nearest points of a block centre the KD-tree query tests for the (few) blocks the cell grid
    cannot settle; ``chunk``: pixels processed per step (sized for the L2 cache).  Ties between
    equidistant neighbours are broken towards the point nearer the block centre.
    """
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
    # Blocks tile a grid of 2 x 2-block cells (see _grid_candidates), which may overhang the image;
    # block 4 * cell + 2 * qy + qx is (qy, qx) in its cell, cells row-major.
    ncy, ncx = -(-H // (2 * s)), -(-W // (2 * s))
    N, P = 4 * ncy * ncx, s * s
    cy, cx = np.divmod(np.arange(ncy * ncx, dtype=np.int32), ncx)
    q = np.arange(4, dtype=np.int32)
    ox0 = ((2 * cx[:, None] + q % 2) * s).ravel()
    oy0 = ((2 * cy[:, None] + q // 2) * s).ravel()
    # From here on points are in cell order.
    cell = (ys // (2 * s)) * ncx + xs // (2 * s)
    perm = np.argsort(cell, kind="stable")
    xs, ys, pvals = xs[perm], ys[perm], pvals[perm]
    counts = np.bincount(cell, minlength=ncy * ncx).reshape(ncy, ncx)
    # Any pixel of a block is within `half_diag` of its centre.  Every point that can be among the k
    # nearest of a pixel of the block lies within d_k(centre) + 2 * half_diag of the centre.
    # Block i's candidates, nearest first: pool[base[i] + slot[i, :need[i]]].
    half_diag = (s - 1) / math.sqrt(2.0)
    need, pool, base, slot = _grid_candidates(xs, ys, counts, s, k, 2.0 * half_diag)
    rest = np.flatnonzero(need == 0)
    tree = None
    if rest.size:  # blocks the grid could not settle: the C nearest points of their centres (KD-tree)
        from scipy.spatial import cKDTree

        tree = cKDTree(np.stack([xs, ys], 1).astype(np.float64))
        centres = np.stack([ox0[rest], oy0[rest]], 1) + (s - 1) / 2.0
        dc, icr = tree.query(centres, k=C, workers=-1)
        dc, icr = dc.reshape(-1, C), icr.reshape(-1, C)
        # need == C: the C candidates may not suffice; those blocks take per-pixel KD queries.
        nr = (dc <= dc[:, k - 1:k] + (2.0 * half_diag + 1e-9)).sum(1)
        if C < n:
            nr[nr >= C] = _PER_PIXEL
        if C > slot.shape[1]:
            slot = np.pad(slot, ((0, 0), (0, C - slot.shape[1])))
        if C > 256:
            slot = slot.astype(np.int32)
        base[rest] = pool.size + C * np.arange(rest.size)
        slot[rest, :C] = np.arange(C)
        pool = np.concatenate([pool, icr.ravel()])
        need[rest] = nr
    need[(ox0 >= W) | (oy0 >= H)] = _OUTSIDE  # blocks wholly in the grid's overhang
    inside = (ox0 + s <= W) & (oy0 + s <= H)
    order = np.lexsort((~inside, need))  # by need; within a need, blocks inside the image first
    need_sorted = need[order]
    edges = np.r_[0, np.flatnonzero(np.diff(need_sorted)) + 1, N]
    # The image, flat, plus one slot that takes the pixels of blocks overhanging its edges (flat indices).
    image = np.empty(H * W + 1, np.float32)
    pix_y, pix_x = np.divmod(np.arange(P), s)
    pixel_offset = (pix_y * W + pix_x)[:, None]  # pixel y * s + x of a block, from its corner

    def targets(b):
        idx = pixel_offset + (oy0[b].astype(np.intp) * W + ox0[b])
        edge = np.flatnonzero((ox0[b] + s > W) | (oy0[b] + s > H))
        if edge.size:
            out = ((ox0[b][edge] + pix_x[:, None]) >= W) | ((oy0[b][edge] + pix_y[:, None]) >= H)
            idx[:, edge] = np.where(out, H * W, idx[:, edge])
        return idx

    # Blocks inside the image are written through a (block row, y, block column, x) view of it.
    tiles = image[:H * W].reshape(H, W)[:H - H % s, :W - W % s].reshape(H // s, s, W // s, s)
    xs32, ys32 = xs.astype(np.int32), ys.astype(np.int32)
    cb = max(1, chunk // P)
    ws = _Workspace(cb * P, k)
    with np.errstate(divide="ignore", invalid="ignore"):  # a point's own pixel (d = 0) is overwritten below
        for a, e in zip(edges[:-1], edges[1:]):
            m = int(need_sorted[a])
            if m == _OUTSIDE:
                continue
            if m == _PER_PIXEL:  # (only blocks of the KD-tree search, so the tree exists)
                b = order[a:e]
                image[targets(b)] = _fill_by_query(tree, pvals, ox0[b], oy0[b], s, k)
                continue
            for c in range(a, e, cb):
                b = order[c:min(c + cb, e)]
                cand = pool[slot[b, :m].T + base[b]]  # (m, B)
                res = _fill_block_chunk(xs32[cand] - ox0[b], ys32[cand] - oy0[b], pvals[cand], s, k, ws)
                if inside[b[-1]]:  # (inside first, so all of them are)
                    tiles[oy0[b] // s, :, ox0[b] // s, :] = res.reshape(s, s, -1).transpose(2, 0, 1)
                else:
                    image[targets(b)] = res
    dense = image[:H * W].reshape(H, W)
    dense[ys, xs] = pvals
    return dense


_PER_PIXEL, _OUTSIDE = -1, -2  # need markers: per-pixel KD queries; nothing to compute


class _Workspace:
    """Buffers reused across chunks: fresh arrays of this size would each be an mmap + page faults."""

    def __init__(self, size: int, k: int):
        self.size = size
        self.ints = [np.empty(size, np.int32) for _ in range(k + 3)]
        self.floats = [np.empty(size, np.float32) for _ in range(4)]
        self.index = np.empty(size, np.intp)  # take() converts other index types first

    def int_buffers(self, shape, dtype):
        n = shape[0] * shape[1]
        if dtype == np.uint16:
            return [buf.view(np.uint16)[:n].reshape(shape) for buf in self.ints]
        if dtype != np.int32:  # wide keys (rare: very distant points) get fresh arrays
            return [np.empty(shape, dtype) for _ in self.ints]
        return [buf[:n].reshape(shape) for buf in self.ints]

    def index_buffer(self, shape):
        return self.index[:shape[0] * shape[1]].reshape(shape)

    def float_buffers(self, shape):
        n = shape[0] * shape[1]
        return [buf[:n].reshape(shape) for buf in self.floats]


def _square_shift(d: np.ndarray, shift: int, view=None) -> np.ndarray:
    """``d^2 << shift`` in place (``d``: a fresh integer array), optionally viewed as ``view`` first."""
    np.multiply(d, d, out=d)
    if view is not None:
        d = d.view(view)
    d <<= shift
    return d


def _fill_block_chunk(rx: np.ndarray, ry: np.ndarray, cvals: np.ndarray, s: int, k: int,
                      ws: _Workspace) -> np.ndarray:
    """IDW of the k nearest of m candidates for B blocks of s x s pixels; (P, B) float32 (a workspace view).

    ``rx, ry`` (m, B) int32: candidate positions relative to each block's origin; ``cvals`` (m, B): their
    values.  Each candidate gets an integer key that orders candidates by squared distance exactly
    (ties by slot) and identifies the candidate; a running min/max network keeps the k smallest.
    Narrow keys ``d^2 << b | slot`` (uint16) when the distances allow, else ``d^2 << q | (slot * B +
    column)`` (int32, or int64 for very distant points).
    """
    m, B = rx.shape
    P = s * s
    # Largest |pixel - candidate| per axis over the block: decides the key width.
    mx = max(int(rx.max()), (s - 1) - int(rx.min()))
    my = max(int(ry.max()), (s - 1) - int(ry.min()))
    d2max = mx * mx + my * my
    sb = max(1, int(m - 1).bit_length())
    if d2max < (1 << (16 - sb)):  # narrow keys; candidate values at (column << sb) | slot
        q, dtype = sb, np.uint16
        offs = np.arange(s, dtype=np.int16)[None, :, None]  # (m, s, B) tables; squares fit: d2max < 2^15
        tx = _square_shift(offs - rx.astype(np.int16)[:, None, :], sb, np.uint16)
        ty = _square_shift(offs - ry.astype(np.int16)[:, None, :], sb, np.uint16)
        ty += np.arange(m, dtype=np.uint16)[:, None, None]
        table = np.zeros((B, 1 << sb), np.float32)
        table[:, :m] = cvals.T
        vflat = table.ravel()
        column_base = np.arange(B, dtype=np.intp) << sb
    else:
        q = max(1, int(m * B - 1).bit_length())
        dtype = np.int32 if d2max < (1 << (31 - q)) else np.int64
        offs = np.arange(s, dtype=dtype)[None, :, None]
        tx = _square_shift(offs - rx[:, None, :].astype(dtype, copy=False), q)
        ty = _square_shift(offs - ry[:, None, :].astype(dtype, copy=False), q)
        ty += (np.arange(m, dtype=dtype)[:, None] * B + np.arange(B, dtype=dtype)[None, :])[:, None, :]
        vflat = cvals.ravel()
        column_base = None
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
    mask = (1 << q) - 1
    tmp = free.pop()
    num, den, w, v = ws.float_buffers((P, B))
    idx = ws.index_buffer((P, B))
    for r, key in enumerate(best):
        np.bitwise_and(key, mask, out=idx, casting="unsafe")
        if column_base is not None:
            idx += column_base
        np.take(vflat, idx, mode="clip", out=v)  # indices are in range: "clip" only skips the checks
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


def _grid_candidates(xs: np.ndarray, ys: np.ndarray, counts: np.ndarray, s: int, k: int, slack: float,
                     max_reach: int = 8, max_pool: int = 128):
    """Candidate points of every s x s block from a grid of 2s x 2s cells (2 x 2 blocks each), no KD-tree.

    ``xs, ys``: the points in cell order (cells row-major); ``counts`` (cells_y, cells_x): points per cell.
    A cell's pool is every point in the (2 r + 1)^2 cells around it.  For each of its blocks the pool is
    sorted by distance to the block centre c (integer keys ``4 d^2 << b | slot``); its first ``need``
    points are those within ``d_k(c) + slack``.  That prefix is complete when ``d_k(c) + slack`` is
    smaller than the distance from c to any pixel outside the pool's cells.  The reach r starts from
    the local point count; cells with a block not proven retry with r + 1 (up to ``max_reach``, at
    most ``_ATTEMPTS`` reaches).
    Blocks are numbered 4 * cell + 2 * qy + qx ((qy, qx): the block in its cell).  Returns ``need``
    (0: not proven, or pool over ``max_pool``), and ``pool, base, slot``: block i's candidates, nearest
    first, are ``pool[base[i] + slot[i, :need[i]]]``.
    """
    ncy, ncx = counts.shape
    S = 2 * s
    nb = 4 * ncy * ncx
    need = np.zeros(nb, np.int64)
    base = np.zeros(nb, np.intp)
    # Keys (2 d)^2 << slot bits (at most 7) must stay below 2^30 for any point of the widest pool;
    # slots and counts are bytes.
    if (2 * math.sqrt(2.0) * (2 * max_reach + 1) * S) ** 2 * 128 >= (1 << 30) or k > max_pool:
        return need, np.zeros(1, np.intp), base, np.zeros((nb, 1), np.uint8)
    grid = _CellGrid(xs, ys, counts, s, k, slack)
    # First reach: the smallest whose point count predicts d_k(c) + slack inside the pool.
    reaches = np.arange(1, max_reach + 1)
    window = grid.window_counts(reaches)  # (reach, cells)
    area = ((2 * reaches + 1) * S).astype(np.float64) ** 2
    dk_guess = np.sqrt(k * area[:, None] / (math.pi * np.maximum(window, 1)))
    fits = dk_guess + slack < (reaches * S + (s + 1) / 2.0)[:, None]
    r_cell = np.where(fits.any(0), fits.argmax(0) + 1, max_reach)
    # Passes at growing reach for the cells with an unproven block; what is left goes to the KD-tree.
    parts = []
    cells = np.arange(ncy * ncx)
    for _ in range(_ATTEMPTS):
        pool_n = window[r_cell[cells] - 1, cells]
        cls = np.searchsorted(_POOL_CLASSES, pool_n)  # similar pool sizes: little padding
        unproven = []
        for c in np.unique(cls[pool_n <= max_pool]):
            sel = cls == c
            blocks, nd, pool, sl = grid.settle(cells[sel], r_cell[cells[sel]], pool_n[sel])
            parts.append((blocks, nd, pool, sl))
            unproven.append(np.unique(blocks[nd == 0] // 4))
        cells = np.concatenate(unproven) if unproven else cells[:0]  # (pools over max_pool: left)
        cells = cells[r_cell[cells] < max_reach]
        if not cells.size:
            break
        r_cell[cells] += 1
    width = max([p[3].shape[1] for p in parts] + [1])
    slot = np.zeros((nb, width), np.uint8)
    pools, offset = [], 0
    for blocks, nd, pool, sl in parts:  # later attempts overwrite earlier ones
        need[blocks] = nd
        base[blocks] = offset + (np.arange(blocks.size) // 4) * pool.shape[1]
        slot[blocks, :sl.shape[1]] = sl
        pools.append(pool.ravel())
        offset += pool.size
    return need, (np.concatenate(pools) if pools else np.zeros(1, np.intp)), base, slot


_POOL_CLASSES = np.array([32, 64, 128])
_ATTEMPTS = 4  # reaches tried per cell


class _CellGrid:
    """Points in cell order, with what :func:`_grid_candidates` needs to build cell pools."""

    def __init__(self, xs, ys, counts, s, k, slack):
        self.s, self.k, self.slack = s, k, slack
        self.ncy, self.ncx = counts.shape
        self.n = xs.size
        self.counts = counts
        # Doubled coordinates (offsets from block centres are integers), then one padding point per cell
        # at its corner, so that padding keys stay small before they get their offset.
        cy, cx = np.divmod(np.arange(self.ncy * self.ncx), self.ncx)
        self.xe = np.r_[2 * xs, 4 * s * cx].astype(np.int32)
        self.ye = np.r_[2 * ys, 4 * s * cy].astype(np.int32)
        # Index of the first point of every cell, plus one column past each row's end.
        starts = np.zeros((self.ncy, self.ncx + 1), np.intp)
        starts[:, 1:] = np.cumsum(counts, 1)
        starts += np.r_[0, np.cumsum(counts.sum(1))[:-1]][:, None]
        self.starts = starts

    def window_counts(self, reaches: np.ndarray) -> np.ndarray:
        """Points in the (2r + 1)^2 cells around every cell, for each r; (len(reaches), cells)."""
        ncy, ncx = self.ncy, self.ncx
        integral = np.zeros((ncy + 1, ncx + 1), np.int64)
        integral[1:, 1:] = self.counts.cumsum(0).cumsum(1)
        cy, cx = np.arange(ncy), np.arange(ncx)
        y0 = np.clip(cy[None, :] - reaches[:, None], 0, ncy)[:, :, None]
        y1 = np.clip(cy[None, :] + reaches[:, None] + 1, 0, ncy)[:, :, None]
        x0 = np.clip(cx[None, :] - reaches[:, None], 0, ncx)[:, None, :]
        x1 = np.clip(cx[None, :] + reaches[:, None] + 1, 0, ncx)[:, None, :]
        w = integral[y1, x1] - integral[y0, x1] - integral[y1, x0] + integral[y0, x0]
        return w.reshape(len(reaches), -1)

    def settle(self, cells: np.ndarray, reach: np.ndarray, pool_n: np.ndarray):
        """Sorted pools of the 4 blocks of each cell.  Returns the blocks (4 * cell + quadrant), their
        need (0: not proven), the pools (cells, width) and the blocks' slots (blocks, max need)."""
        s, k, n = self.s, self.k, self.n
        S = 2 * s
        nc = cells.size
        width = max(int(pool_n.max()), k)
        sb = max(1, int(width - 1).bit_length())
        cy, cx = np.divmod(cells, self.ncx)
        # Each pool is 2 r + 1 runs of consecutive cells, i.e. of consecutive points.
        rmax = int(reach.max())
        dy = np.arange(-rmax, rmax + 1)
        rows = cy[:, None] + dy[None, :]
        use = (rows >= 0) & (rows < self.ncy) & (np.abs(dy)[None, :] <= reach[:, None])
        rows = np.clip(rows, 0, self.ncy - 1)
        lo = self.starts[rows, np.maximum(cx - reach, 0)[:, None]].ravel()
        lens = np.where(use.ravel(), self.starts[rows, np.minimum(cx + reach, self.ncx - 1)[:, None] + 1].ravel() - lo, 0)
        first = np.cumsum(lens) - lens  # where each run starts in the flat list of all pools
        cell_first = np.cumsum(pool_n) - pool_n
        t = np.arange(int(pool_n.sum()))
        pool = np.empty((nc, width), np.intp)
        pool[:] = (n + cells)[:, None]  # the cell's padding point
        pool.ravel()[t + np.repeat(np.arange(nc) * width - cell_first, pool_n)] = t + np.repeat(lo - first, lens)
        px, py = self.xe[pool], self.ye[pool]
        # Key tails: the slot, plus an offset beyond every real key for padding.
        tail = (pool >= n).astype(np.int32)
        tail <<= 30
        tail += np.arange(width, dtype=np.int32)[None, :]
        keys = np.empty((nc, 2, 2, width), np.int32)
        dxq = [_square_shift(px - (2 * s * (2 * cx + qx) + s - 1).astype(np.int32)[:, None], sb) for qx in range(2)]
        for qy in range(2):
            d = _square_shift(py - (2 * s * (2 * cy + qy) + s - 1).astype(np.int32)[:, None], sb)
            d += tail
            for qx in range(2):
                np.add(d, dxq[qx], out=keys[:, qy, qx, :])
        keys = keys.reshape(4 * nc, width)
        keys.sort(1)
        bound = np.sqrt((keys[:, k - 1] >> sb).astype(np.float64)) / 2.0 + self.slack
        thr = np.minimum((np.floor(4.0 * bound * bound + 1e-6).astype(np.int64) + 1) << sb, 1 << 30)
        need = (keys < thr.astype(np.int32)[:, None]).view(np.uint8).sum(1, dtype=np.uint8).astype(np.int64)
        # Distance from each block centre to the nearest pixel outside the pool's cells (image edge: none).
        q = np.arange(2)
        bcx = s * (2 * cx[:, None] + q) + (s - 1) / 2.0  # (cells, qx)
        bcy = s * (2 * cy[:, None] + q) + (s - 1) / 2.0
        r = reach[:, None]
        gx = np.minimum(np.where((cx[:, None] - r) <= 0, np.inf, bcx - (cx[:, None] - r) * S + 1),
                        np.where((cx[:, None] + r) >= self.ncx - 1, np.inf, (cx[:, None] + r + 1) * S - bcx))
        gy = np.minimum(np.where((cy[:, None] - r) <= 0, np.inf, bcy - (cy[:, None] - r) * S + 1),
                        np.where((cy[:, None] + r) >= self.ncy - 1, np.inf, (cy[:, None] + r + 1) * S - bcy))
        clear = np.minimum(gy[:, :, None], gx[:, None, :]).ravel()  # (cells, qy, qx)
        proven = (np.repeat(pool_n, 4) >= k) & (bound < clear)
        need = np.where(proven, need, 0)
        mm = max(int(need.max()), 1)
        slot = np.empty((4 * nc, mm), np.uint8)
        np.bitwise_and(keys[:, :mm], (1 << sb) - 1, out=slot, casting="unsafe")
        blocks = (cells[:, None] * 4 + np.arange(4)[None, :]).ravel()
        return blocks, need, pool, slot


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
