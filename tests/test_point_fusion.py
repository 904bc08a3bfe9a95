"""Point fusion at the output's resolution against the full-resolution check it replaces (issue 28).

The full-resolution algorithm is frozen here (a copy of murre/fusion/points.py before the change), so
``keep_all=true`` is compared byte for byte with what it wrote, and the default (output-resolution) path
with the full-resolution cloud merged per voxel, computed here with plain numpy.
"""
from __future__ import annotations

import tracemalloc
from dataclasses import replace

import numpy as np
import pytest

from murre.fusion import FusionView, PointFusionOptions, PointStreamWriter, fuse_points, read_points_ply
from murre.fusion.points import voxel_tiles
from murre.scene.synthetic import SyntheticSceneConfig, generate_scene

QUIET = dict(log=lambda s: None, progress=False)
VOXEL = 0.12  # about 4-8 pixels at the room's distances at 160x120: tiles up to 4x4


@pytest.fixture(scope="module")
def ring(tmp_path_factory):
    """12 views of a room (160x120) whose depth carries a smooth per-view relative error of up to 3 %:
    neighbours agree (1 % bound) in patches, as with estimated depth."""
    root = tmp_path_factory.mktemp("ring")
    syn = generate_scene(root / "scene", SyntheticSceneConfig(seed=5, kind="room", num_views=12, width=160, height=120))
    views = []
    for i, v in enumerate(syn.views):
        d = syn.load_depth(v.name).astype(np.float32)
        yy, xx = np.mgrid[:d.shape[0], :d.shape[1]] / 40.0
        d = d * (1 + 0.03 * np.sin(xx * (1 + 0.1 * i) + i) * np.cos(yy * (1.3 - 0.05 * i) - 2 * i)).astype(np.float32)
        p = root / f"{v.name}.npy"
        np.save(p, d)
        views.append(FusionView(name=v.name, width=v.width, height=v.height, K=v.K, cam_from_world=v.cam_from_world,
                                depth_path=p, image_path=syn.image_path(v.name)))
    n = len(views)
    nb = {views[i].name: [views[(i + o) % n].name for o in (1, -1, 2, -2, 3)] for i in range(n)}
    return views, nb


# ------------------------------------------------------------------ the algorithm before issue 28 (frozen)
def _old_backproject(K, T, cols, rows, d):
    x = ((cols + 0.5) - K[0, 2]) / K[0, 0]
    y = ((rows + 0.5) - K[1, 2]) / K[1, 1]
    Xc = np.stack([x * d, y * d, d], 1)
    R, t = T[:, :3], T[:, 3]
    return (Xc - t) @ R


def _old_project(K, T, X):
    Xc = X @ T[:, :3].T + T[:, 3]
    z = Xc[:, 2]
    zs = np.where(z > 0, z, 1.0)
    return Xc[:, 0] / zs * K[0, 0] + K[0, 2], Xc[:, 1] / zs * K[1, 1] + K[1, 2], z


def _old_counts(ref, ref_depth, rows, cols, neighbours, max_px, max_rel, depth_max):
    h, w = ref_depth.shape
    Ki, Ti = ref.K_at(w, h), ref.cam_from_world
    d = ref_depth[rows, cols].astype(np.float64)
    X = _old_backproject(Ki, Ti, cols, rows, d)
    count = np.zeros(len(X), np.int32)
    acc = X.copy()
    for view, Dj in neighbours:
        hj, wj = Dj.shape
        Kj, Tj = view.K_at(wj, hj), view.cam_from_world
        u, v, z = _old_project(Kj, Tj, X)
        cj, rj = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
        ok = (z > 0) & (cj >= 0) & (cj < wj) & (rj >= 0) & (rj < hj)
        idx = np.nonzero(ok)[0]
        dj = Dj[rj[idx], cj[idx]].astype(np.float64)
        good = (dj > 0) & (dj <= depth_max)
        idx, dj = idx[good], dj[good]
        if len(idx) == 0:
            continue
        Xj = _old_backproject(Kj, Tj, cj[idx], rj[idx], dj)
        ui, vi, zi = _old_project(Ki, Ti, Xj)
        err = np.hypot(ui - (cols[idx] + 0.5), vi - (rows[idx] + 0.5))
        rel = np.abs(zi - d[idx]) / d[idx]
        agree = (zi > 0) & (err <= max_px) & (rel <= max_rel)
        a = idx[agree]
        count[a] += 1
        acc[a] += Xj[agree]
    return X, count, acc


def _old_points(views, nb, min_consistent=2, num_neighbors=8, stride=1, depth_max=np.inf):
    """Every consistent pixel's fused point and colour, in the order the old code streamed them."""
    by = {v.name: v for v in views}
    out_p, out_c = [], []
    for ref in views:
        D = ref.load_depth()
        h, w = D.shape
        mask = (D > 0) & (D <= depth_max)
        if stride > 1:
            sub = np.zeros_like(mask)
            sub[::stride, ::stride] = True
            mask &= sub
        rows, cols = np.nonzero(mask)
        names = [n for n in nb.get(ref.name, []) if n in by and n != ref.name][:num_neighbors]
        X, count, acc = _old_counts(ref, D, rows, cols, [(by[n], by[n].load_depth()) for n in names], 1.0, 0.01,
                                    depth_max)
        keep = count >= min_consistent
        if not keep.any():
            continue
        out_p.append(acc[keep] / (count[keep] + 1)[:, None])
        out_c.append(ref.load_color(w, h)[rows[keep], cols[keep]])
    return out_p, out_c


def _per_voxel_mean(P, voxel):
    """The old default's output: the mean of the points in each occupied voxel (numpy, from the definition)."""
    keys = np.floor(P / voxel).astype(np.int64)
    _, inv, n = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    return np.stack([np.bincount(inv, weights=P[:, j]) for j in range(3)], 1) / n[:, None]


def _chamfer(A, B):
    from scipy.spatial import cKDTree

    return 0.5 * (cKDTree(B).query(A)[0].mean() + cKDTree(A).query(B)[0].mean())


# ------------------------------------------------------------------ tests
@pytest.mark.parametrize("stride", [1, 2])
def test_keep_all_is_byte_identical_to_the_full_resolution_check(ring, tmp_path, stride):
    views, nb = ring
    res = fuse_points(views, tmp_path / "new.ply", PointFusionOptions(keep_all=True, num_neighbors=5, stride=stride),
                      neighbors=nb, voxel_size=VOXEL, **QUIET)  # keep_all: the voxel is not used
    old_p, old_c = _old_points(views, nb, num_neighbors=5, stride=stride)
    with PointStreamWriter(tmp_path / "old.ply", colors=True) as w:
        for p, c in zip(old_p, old_c):
            w.add(p, c)
    assert res.count == sum(len(p) for p in old_p) > 1000
    assert (tmp_path / "new.ply").read_bytes() == (tmp_path / "old.ply").read_bytes()


def test_output_resolution_cloud_is_the_full_resolution_one_within_the_voxel(ring, tmp_path):
    views, nb = ring
    res = fuse_points(views, tmp_path / "fast.ply", PointFusionOptions(num_neighbors=5), neighbors=nb,
                      voxel_size=VOXEL, **QUIET)
    fast, C = read_points_ply(tmp_path / "fast.ply")
    old_p, _ = _old_points(views, nb, num_neighbors=5)
    full = _per_voxel_mean(np.concatenate(old_p), VOXEL)
    assert C is not None and len(fast) == res.count
    assert abs(len(fast) / len(full) - 1) <= 0.05, (len(fast), len(full))
    assert _chamfer(fast, full) <= 0.5 * VOXEL
    # and it did check fewer pixels: the point of the output-resolution path
    assert res.stats["checked"] < 0.7 * res.stats["pixels"], res.stats
    assert 0.1 < sum(len(p) for p in old_p) / res.stats["pixels"] < 0.5  # the scene is partly consistent


def test_output_resolution_memory_does_not_grow_with_the_views(ring, tmp_path, monkeypatch):
    """Streaming: the reference view, ``cache_size`` neighbour maps and the per-voxel sums are held, not the
    views.  Fusing 4 views, then the same 4 views three times over (12 views, the same voxels), peaks at the
    same memory (numpy's allocations, traced; the merge buffer made small so it cannot hide growth)."""
    import murre.fusion.points as points

    views, _ = ring
    four = views[:4]
    nb = {v.name: [u.name for u in four if u is not v] for v in four}
    twelve = list(four) + [replace(v, name=f"{v.name}#{k}") for k in (1, 2) for v in four]
    nb.update({f"{v.name}#{k}": nb[v.name] for k in (1, 2) for v in four})

    class SmallBuffer(points.VoxelMerge):
        def __init__(self, voxel_size):
            super().__init__(voxel_size, buffer=1024)

    monkeypatch.setattr(points, "VoxelMerge", SmallBuffer)
    opt = PointFusionOptions(num_neighbors=3, cache_size=2, threads=1)

    def peak(vs):
        tracemalloc.start()
        res = fuse_points(vs, tmp_path / f"p{len(vs)}.ply", opt, neighbors=nb, voxel_size=VOXEL, **QUIET)
        _, top = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        return top, res

    peak(four)  # first-use allocations (imports, caches) out of the way
    (small, r4), (large, r12) = peak(four), peak(twelve)
    assert r12.count == r4.count and r12.stats["checked"] == 3 * r4.stats["checked"]
    per_view = four[0].load_depth().nbytes + four[0].load_color(four[0].width, four[0].height).nbytes
    assert large < small + 0.5 * per_view, (small, large, per_view)


def test_voxel_tiles_partition_the_pixels_with_depth_at_the_footprint():
    rng = np.random.default_rng(0)
    depth = rng.uniform(1.0, 6.0, (37, 53)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.03] = 0  # holes
    depth[:, 40:] = np.linspace(1.0, 1.2, 13, dtype=np.float32)  # a near, smooth band: large tiles
    valid = depth > 0
    K = np.array([[100.0, 0, 26], [0, 100.0, 18], [0, 0, 1]])
    voxel, spv = 0.2, 1.5
    rows, cols, sizes = voxel_tiles(depth, valid, K, voxel, spv)
    cover = np.zeros(depth.shape, np.int32)
    allow = np.where(valid, voxel * 100.0 / (spv * np.where(valid, depth, 1)), 0)
    for r, c, s in zip(rows, cols, sizes):
        assert s & (s - 1) == 0 and r % s == 0 and c % s == 0  # an aligned power-of-two tile
        tile = allow[r:r + s, c:c + s]
        assert tile.shape == (s, s) and (tile >= s).all() or s == 1 and tile.min() > 0
        pr, pc, ps = (r // (2 * s)) * 2 * s, (c // (2 * s)) * 2 * s, 2 * s  # its parent does not fit
        parent = allow[pr:pr + ps, pc:pc + ps]
        assert parent.shape != (ps, ps) or parent.min() < ps
        cover[r:r + s, c:c + s] += 1
    assert (cover == valid).all()  # every pixel with depth in exactly one tile, none without
    assert sizes.max() >= 4


@pytest.mark.parametrize("size", [(160, 120), (107, 80)])
def test_colors_at_are_load_color_at_those_pixels(ring, size):
    """The output-resolution path reads only the colours it keeps (8-bit resize): the full float image's
    values at those pixels up to rounding."""
    view = ring[0][3]
    w, h = size
    rng = np.random.default_rng(1)
    rows, cols = rng.integers(0, h, 500), rng.integers(0, w, 500)
    got = view.colors_at(rows, cols, w, h)
    want = view.load_color(w, h)[rows, cols]
    assert got.dtype == np.float32 and got.shape == want.shape
    assert np.abs(got - want).max() <= 1.01 / 255
