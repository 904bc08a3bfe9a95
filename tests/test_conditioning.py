import math
import warnings

import numpy as np
import pytest
import scipy.spatial
from scipy.spatial import cKDTree

import murre.depth.conditioning as cond
import murre.depth.knn as knn
from murre.depth.conditioning import EmptyConditioningWarning, Normalization, build_conditioning, compute_normalization, distance_map
from murre.depth.knn import knn_densify, knn_densify_reference, knn_fill


def _random_sparse(H, W, n, seed=0, clustered=False, centres=8, sigma=10.0):
    rng = np.random.default_rng(seed)
    if clustered:  # SfM-like: points gathered on textured regions
        c = rng.uniform([0, 0], [W, H], (centres, 2))
        p = np.round(c[rng.integers(0, centres, n)] + rng.normal(0, sigma, (n, 2))).astype(int)
        p = np.clip(p, 0, [W - 1, H - 1])
        xs, ys = p[:, 0], p[:, 1]
    else:
        idx = rng.choice(H * W, n, replace=False)
        ys, xs = np.divmod(idx, W)
    valid = np.zeros((H, W), bool)
    valid[ys, xs] = True
    vals = np.zeros((H, W), np.float32)
    vals[valid] = rng.random(int(valid.sum()), dtype=np.float32)
    return vals, valid


def _no_tie_mask(valid, k):
    """Pixels whose k nearest points are unambiguous (no tie at the k-th distance)."""
    H, W = valid.shape
    ys, xs = np.nonzero(valid)
    kk = min(k + 1, xs.size)
    d, _ = cKDTree(np.stack([xs, ys], 1)).query(np.stack(np.meshgrid(np.arange(W), np.arange(H)), -1).reshape(-1, 2), k=kk)
    d = d.reshape(H, W, kk)
    if kk <= k:
        return np.ones((H, W), bool)
    return ~np.isclose(d[..., k - 1], d[..., k])


@pytest.mark.parametrize("n,k,clustered,block", [(40, 3, False, None), (300, 3, False, None), (300, 3, True, None),
                                                 (2000, 3, False, None), (300, 1, False, 5), (300, 5, True, 3),
                                                 (2, 3, False, None), (1, 3, False, None)])
def test_knn_matches_reference(n, k, clustered, block):
    vals, valid = _random_sparse(100, 150, n, seed=n + k, clustered=clustered)
    fast = knn_densify(vals, valid, k=k, block=block)
    ref = knn_densify_reference(vals, valid, k=k)
    ok = _no_tie_mask(valid, k)
    assert ok.mean() > 0.6
    np.testing.assert_allclose(fast[ok], ref[ok], rtol=0, atol=2e-6)
    np.testing.assert_array_equal(fast[valid], vals[valid])  # valid pixels keep their value


def test_knn_known_values():
    vals = np.zeros((1, 5), np.float32)
    valid = np.zeros((1, 5), bool)
    vals[0, 0], vals[0, 4] = 1.0, 0.0
    valid[0, [0, 4]] = True
    out = knn_densify(vals, valid, k=2)
    # pixel 1: distances 1 and 3 -> weights 1, 1/3 -> (1*1 + 0)/(4/3) = 0.75
    np.testing.assert_allclose(out[0], [1.0, 0.75, 0.5, 0.25, 0.0], atol=1e-6)


def test_normalization_constants():
    d = np.linspace(1.0, 10.0, 1001)
    norm = compute_normalization(d, np.ones_like(d, bool))
    assert norm.d_min == pytest.approx(0.8 * np.percentile(d, 2))
    assert norm.d_max == pytest.approx(1.2 * np.percentile(d, 98))
    n = norm.normalize(d)
    assert n.min() >= 0 and n.max() <= 1
    np.testing.assert_allclose(norm.denormalize(norm.normalize(5.0)), 5.0)
    # degenerate range guarded
    c = compute_normalization(np.full(10, 2.0), np.ones(10, bool))
    assert c.d_max - c.d_min >= 1e-6 - 1e-12
    assert compute_normalization(np.zeros(5), np.zeros(5, bool)) is None
    # max_depth pre-clips
    m = compute_normalization(d, np.ones_like(d, bool), max_depth=5.0)
    assert m.d_max == pytest.approx(6.0)


def _view_with_near_outlier():
    depth = np.zeros((20, 20), np.float32)
    valid = np.zeros((20, 20), bool)
    depth[2, 2], valid[2, 2] = 0.1, True  # far below 0.8 x P2 -> normalises to 0: a near outlier
    depth[15, 15], valid[15, 15] = 10.0, True
    rng = np.random.default_rng(0)
    for i in range(50):
        y, x = rng.integers(0, 20, 2)
        if not valid[y, x]:
            depth[y, x], valid[y, x] = rng.uniform(4, 6), True
    return depth, valid


def test_validity_is_a_mask_not_zero():
    """keep_near_outliers=True: a point clipped to d_min stays valid at 0 (not taken for an empty pixel)."""
    depth, valid = _view_with_near_outlier()
    c = build_conditioning(depth, valid, keep_near_outliers=True)
    assert c.valid[2, 2] and c.sparse[2, 2] == 0.0 and c.dense[2, 2] == 0.0 and c.num_dropped == 0
    assert c.distance[2, 2] == 0.0
    # neighbours of the zero-valued valid point are pulled towards 0 by it (it was not treated as missing)
    c2 = build_conditioning(np.where((np.arange(400).reshape(20, 20) == 42), 0, depth), None,
                            keep_near_outliers=True)
    assert c.dense[2, 3] < c2.dense[2, 3]


def test_near_outliers_are_dropped_like_the_release():
    """Default (the release): the range comes from every point, then a point with n <= 0 is empty; points
    above d_max stay, at 1.  Expected maps from plain numpy / scipy over the kept points."""
    depth, valid = _view_with_near_outlier()
    depth[17, 3], valid[17, 3] = 40.0, True  # far outlier: above 1.2 x P98
    depth[9, 11], valid[9, 11] = 0.1, True  # a second near outlier
    free = np.flatnonzero(~valid)[::7][:30]  # more bulk points: P2 lies just above the pair
    depth.flat[free], valid.flat[free] = np.linspace(4.0, 6.0, free.size), True
    vals = depth[valid].astype(np.float64)
    lo, hi = 0.8 * np.percentile(vals, 2), 1.2 * np.percentile(vals, 98)
    assert 0.1 < lo < 4.0 and 40.0 > hi  # the construction: 2 near points, 1 far point
    n = (np.clip(depth.astype(np.float64), lo, hi) - lo) / (hi - lo)  # the whole map, empty pixels too
    kept = n > 0
    assert kept.sum() == valid.sum() - 2 and kept[17, 3] and n[17, 3] == 1.0

    c = build_conditioning(depth, valid)
    assert (c.normalization.d_min, c.normalization.d_max) == pytest.approx((lo, hi), rel=1e-12)
    np.testing.assert_array_equal(c.valid, kept)
    np.testing.assert_array_equal(c.dropped, valid & ~kept)
    assert c.num_dropped == 2 and c.num_points == kept.sum()
    assert c.sparse[2, 2] == 0.0 and c.sparse[17, 3] == pytest.approx(1.0, abs=1e-6)
    # densification: IDW over the kept points' k = 3 nearest (pixels with a tie at the 3rd distance left out)
    ys, xs = np.nonzero(kept)
    gy, gx = np.mgrid[0:20, 0:20]
    dist, idx = cKDTree(np.stack([xs, ys], 1)).query(np.stack([gx.ravel(), gy.ravel()], 1), k=4)
    w = 1.0 / np.maximum(dist[:, :3], 1e-300)
    expect = ((w * n[ys, xs][idx[:, :3]]).sum(1) / w.sum(1)).reshape(20, 20)
    expect[kept] = n[kept]
    ok = ~np.isclose(dist[:, 2], dist[:, 3]).reshape(20, 20)
    assert ok[2, 2] and ok.mean() > 0.6
    np.testing.assert_allclose(c.dense[ok], expect[ok], atol=1e-6)
    assert 0 < c.dense[2, 2] < 1  # the dropped pixel is filled from the kept points
    # distance map: to the nearest KEPT point (exact Euclidean with precise_distance)
    from scipy.ndimage import distance_transform_edt
    edt = distance_transform_edt(~kept) / math.hypot(20, 20) * 10
    np.testing.assert_allclose(build_conditioning(depth, valid, precise_distance=True).distance, edt, atol=1e-4)
    assert c.distance[2, 2] > 0 and np.all(c.distance[kept] == 0)
    # keep_near_outliers: every point valid; the near ones at 0
    kept_all = build_conditioning(depth, valid, keep_near_outliers=True)
    np.testing.assert_array_equal(kept_all.valid, valid)
    assert kept_all.num_dropped == 0 and kept_all.sparse[2, 2] == 0.0 and kept_all.distance[2, 2] == 0.0


def test_point_exactly_at_d_min_is_dropped():
    depth = np.zeros((6, 8), np.float32)
    depth[1, 1], depth[4, 6], depth[2, 5] = 1.0, 2.0, 3.0
    c = build_conditioning(depth, normalization=Normalization(1.0, 3.0))
    assert c.dropped[1, 1] and not c.valid[1, 1] and c.num_points == 2
    # every point at or below a given d_min: constant conditioning, like a view without points
    with pytest.warns(EmptyConditioningWarning, match="at or below d_min"):
        e = build_conditioning(depth, normalization=Normalization(5.0, 6.0))
    assert e.num_points == 0 and e.num_dropped == 3 and np.all(e.dense == 0)
    assert e.normalization == Normalization(5.0, 6.0)
    with pytest.raises(ValueError, match="at or below d_min"):
        build_conditioning(depth, normalization=Normalization(5.0, 6.0), on_empty="raise")


def test_distance_map_definition():
    valid = np.zeros((30, 40), bool)
    valid[10, 10] = True
    dm = distance_map(valid, precise=True)
    yy, xx = np.mgrid[0:30, 0:40]
    exact = np.hypot(yy - 10, xx - 10) / math.hypot(30, 40) * 10
    np.testing.assert_allclose(dm, exact, atol=1e-4)
    dm5 = distance_map(valid)  # OpenCV 5x5 mask (the release): close to exact
    assert np.abs(dm5 - exact).max() < 0.02 * exact.max()
    assert distance_map(np.zeros((4, 4), bool)).sum() == 0


def test_build_conditioning_end_to_end():
    rng = np.random.default_rng(3)
    H, W = 48, 64
    yy, xx = np.mgrid[0:H, 0:W]
    gt = (2.0 + 0.02 * xx + 0.01 * yy).astype(np.float32)  # smooth plane
    valid = rng.random((H, W)) < 0.05
    c = build_conditioning(np.where(valid, gt, 0), knn_k=3)
    assert c.dense.dtype == np.float32 and c.dense.shape == (H, W)
    assert 0 <= c.dense.min() and c.dense.max() <= 1
    dense_metric = c.normalization.denormalize(c.dense)
    assert np.median(np.abs(dense_metric - gt) / gt) < 0.02
    assert np.all(c.distance[c.valid] == 0) and c.distance[~c.valid].min() > 0
    k0 = build_conditioning(np.where(valid, gt, 0), knn_k=0)
    assert np.all(k0.dense[~valid] == 0)
    nd = build_conditioning(np.where(valid, gt, 0), use_distance=False)
    assert np.all(nd.distance == 0)
    fixed = build_conditioning(np.where(valid, gt, 0), normalization=Normalization(1.0, 5.0))
    assert fixed.normalization == Normalization(1.0, 5.0)


def test_empty_view_warns_or_raises():
    with pytest.warns(EmptyConditioningWarning):
        c = build_conditioning(np.zeros((8, 8), np.float32))
    assert c.num_points == 0 and np.all(c.dense == 0) and np.all(c.distance == 0)
    with pytest.raises(ValueError):
        build_conditioning(np.zeros((8, 8), np.float32), on_empty="raise")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError):
            build_conditioning(np.zeros((8,), np.float32))


def test_nan_sparse_depth_is_invalid():
    d = np.zeros((10, 10), np.float32)
    d[1, 1], d[5, 5], d[8, 8] = np.nan, 3.0, 4.0
    c = build_conditioning(d)
    assert not c.valid[1, 1] and c.num_points == 2 and np.isfinite(c.dense).all()


def _assert_matches_reference(vals, valid, k=3, min_unambiguous=0.6, **kw):
    fast = knn_densify(vals, valid, k=k, **kw)
    ref = knn_densify_reference(vals, valid, k=k)
    ok = _no_tie_mask(valid, k)
    assert ok.mean() >= min_unambiguous
    np.testing.assert_allclose(fast[ok], ref[ok], rtol=0, atol=2e-6)
    np.testing.assert_array_equal(fast[valid], vals[valid])


def test_knn_far_points_use_wide_keys():
    # A few points far apart in a large image: squared distances too large for the int32 key layout.
    # (Large chunks: more index bits in the key, fewer left for the distance.)
    vals, valid = _random_sparse(700, 900, 6, seed=5)
    _assert_matches_reference(vals, valid, k=3, chunk=1 << 20)
    dtypes = []
    real = knn._Workspace.int_buffers
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(knn._Workspace, "int_buffers",
                   lambda self, shape, dtype: dtypes.append(dtype) or real(self, shape, dtype))
        knn_densify(vals, valid, chunk=1 << 20)
    assert np.int64 in dtypes and np.int32 in dtypes  # both key widths were exercised


def _without_grid(xs, ys, counts, s, k, slack):
    """_grid_candidates that settles nothing: every block goes to the KD-tree search."""
    nb = 4 * counts.size
    return np.zeros(nb, np.int64), np.zeros(1, np.intp), np.zeros(nb, np.intp), np.zeros((nb, 1), np.uint8)


class _TreeSpy:
    """Counts KD-trees built and per-pixel fallback blocks."""

    def __init__(self, mp):
        self.trees = 0
        self.per_pixel = 0
        real_tree, real_fill = scipy.spatial.cKDTree, knn._fill_by_query

        def tree(*a, **kw):
            self.trees += 1
            return real_tree(*a, **kw)

        def fill(tree_, pvals, ox, oy, s, k):
            self.per_pixel += len(ox)
            return real_fill(tree_, pvals, ox, oy, s, k)

        mp.setattr(scipy.spatial, "cKDTree", tree)
        mp.setattr(knn, "_fill_by_query", fill)


def test_knn_kdtree_search_and_per_pixel_fallback():
    # Without the cell grid every block takes the KD-tree query of its centre; with few candidates many
    # blocks cannot be proven and take per-pixel queries.  The result must not change.
    vals, valid = _random_sparse(120, 160, 400, seed=7, clustered=True)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(knn, "_grid_candidates", _without_grid)
        spy = _TreeSpy(mp)
        _assert_matches_reference(vals, valid, k=3, candidates=10, block=8)  # some blocks proven, some not
        assert spy.trees >= 1 and 0 < spy.per_pixel
        spy.per_pixel = 0
        _assert_matches_reference(vals, valid, k=3, candidates=4, block=8)  # none proven
        assert spy.per_pixel == math.ceil(120 / 8) * math.ceil(160 / 8)  # every block in the image
    _assert_matches_reference(vals, valid, k=3, chunk=64)  # many tiny chunks


def test_knn_grid_settles_typical_views_without_kdtree():
    vals, valid = _random_sparse(136, 240, 120, seed=3)  # ~3000 points at 680x1200, scaled down 5x
    with pytest.MonkeyPatch.context() as mp:
        spy = _TreeSpy(mp)
        dtypes = []
        real = knn._Workspace.int_buffers
        mp.setattr(knn._Workspace, "int_buffers",
                   lambda self, shape, dtype: dtypes.append(dtype) or real(self, shape, dtype))
        _assert_matches_reference(vals, valid, k=3)
        assert spy.trees == 1  # the reference's own tree only: the grid proved every block
        assert np.uint16 in dtypes and np.int64 not in dtypes  # narrow keys where distances allow


def test_knn_far_and_dense_regions_leave_the_grid():
    # A few points in one corner of a large image: far blocks are beyond any cell pool (KD-tree);
    # a dense cluster: cell pools over the size limit (KD-tree, then per-pixel queries).
    H, W = 700, 900
    valid = np.zeros((H, W), bool)
    rng = np.random.default_rng(8)
    valid[rng.integers(0, 40, 30), rng.integers(0, 40, 30)] = True
    vals = np.where(valid, rng.random((H, W)), 0).astype(np.float32)
    with pytest.MonkeyPatch.context() as mp:
        spy = _TreeSpy(mp)
        _assert_matches_reference(vals, valid, k=3)
        assert spy.trees == 2  # the search's tree and the reference's
    valid = np.zeros((300, 400), bool)
    valid[rng.integers(100, 160, 2500), rng.integers(200, 260, 2500)] = True
    valid[rng.integers(0, 300, 300), rng.integers(0, 400, 300)] = True
    vals = np.where(valid, rng.random(valid.shape), 0).astype(np.float32)
    with pytest.MonkeyPatch.context() as mp:
        spy = _TreeSpy(mp)
        _assert_matches_reference(vals, valid, k=3)
        assert spy.trees == 2 and spy.per_pixel > 0


@pytest.mark.parametrize("shape", [(37, 1000), (101, 157), (680, 1200)])
@pytest.mark.parametrize("clustered", [False, True])
def test_knn_matches_reference_at_benchmark_density(shape, clustered):
    # ~3000 points per 680x1200 view; image sizes that are and are not whole cells.
    H, W = shape
    n = max(3, round(3000 * H * W / (680 * 1200)))
    vals, valid = _random_sparse(H, W, n, seed=H + W + clustered, clustered=clustered, centres=40,
                                 sigma=0.06 * max(H, W))
    _assert_matches_reference(vals, valid, k=3)


@pytest.mark.parametrize("k", [1, 2, 4])
def test_knn_other_k_at_benchmark_density(k):
    vals, valid = _random_sparse(136, 240, 120, seed=11 + k)  # ~3000 points at 680x1200, scaled down 5x
    _assert_matches_reference(vals, valid, k=k)


def test_knn_fill_equals_knn_densify():
    vals, valid = _random_sparse(50, 70, 90, seed=2)
    ys, xs = np.nonzero(valid)
    np.testing.assert_array_equal(knn_fill(xs, ys, vals[ys, xs], valid.shape), knn_densify(vals, valid))
    assert not knn_fill(np.zeros(0, int), np.zeros(0, int), np.zeros(0), (4, 5)).any()
    with pytest.raises(ValueError):
        knn_fill(xs, ys, vals[ys, xs], valid.shape, k=0)


@pytest.mark.parametrize("seed", range(12))
def test_knn_random_configurations_match_reference(seed):
    # Random image sizes, densities (a few points to a third of the pixels), layouts, k and block sizes.
    rng = np.random.default_rng(100 + seed)
    H, W = (int(v) for v in rng.integers(9, 180, 2))
    n = int(min(H * W // 3, max(1, round(10 ** rng.uniform(0, np.log10(H * W / 3))))))
    vals, valid = _random_sparse(H, W, n, seed=seed, clustered=bool(seed % 2))
    k = int(rng.integers(1, 6))
    block = None if seed % 3 else int(rng.integers(2, 12))
    _assert_matches_reference(vals, valid, k=k, min_unambiguous=0.0, block=block)


def test_distance_map_thread_errors_reach_the_caller():
    vals, valid = _random_sparse(30, 40, 20, seed=1)

    def broken(*a, **kw):
        raise RuntimeError("distance transform failed")

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(cond, "distance_map", broken)
        with pytest.raises(RuntimeError, match="distance transform failed"):
            build_conditioning(np.where(valid, 1.0 + vals, 0), valid)


def test_given_mask_drops_non_finite_depths():
    vals, valid = _random_sparse(40, 50, 60, seed=4)
    depth = np.where(valid, 1.0 + vals, 0).astype(np.float32)
    ys, xs = np.nonzero(valid)
    depth[ys[0], xs[0]] = np.nan
    depth[ys[1], xs[1]] = np.inf
    mask = valid.copy()
    c = build_conditioning(depth, mask)
    assert not c.valid[ys[0], xs[0]] and not c.valid[ys[1], xs[1]]
    assert c.num_points == valid.sum() - 2 and np.isfinite(c.dense).all()
    assert mask.sum() == valid.sum()  # the caller's mask is not modified
    ref = build_conditioning(np.where(c.valid, depth, 0), c.valid)
    np.testing.assert_array_equal(c.dense, ref.dense)
    np.testing.assert_array_equal(c.distance, distance_map(c.valid))
