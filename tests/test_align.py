import numpy as np
import pytest

from murre.depth.align import AlignmentWarning, align_depth, fit_alignment


def _data(n=3000, scale=2.5, shift=0.7, outliers=0.3, noise=1e-4, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.uniform(1, 10, n)
    t = scale * p + shift + rng.normal(0, noise, n)
    o = rng.random(n) < outliers
    t[o] = rng.uniform(0, 40, o.sum())
    return p, t, o


def test_ransac_recovers_scale_shift_with_30pct_outliers():
    p, t, _ = _data()
    fit = fit_alignment(p, t, "ransac", seed=0)
    assert fit.fallback is None
    assert abs(fit.scale - 2.5) / 2.5 < 1e-3
    assert abs(fit.shift - 0.7) / 0.7 < 1e-3
    # least squares is pulled away by the outliers
    ls = fit_alignment(p, t, "least_squares")
    assert abs(ls.scale - 2.5) / 2.5 > 0.05


def test_ransac_is_seeded():
    p, t, _ = _data(outliers=0.45, noise=0.01)
    a = fit_alignment(p, t, "ransac", seed=7, max_trials=50)
    b = fit_alignment(p, t, "ransac", seed=7, max_trials=50)
    assert a == b


def test_threshold_is_relative_to_depth_range():
    p, t, o = _data(outliers=0.0, noise=0.0)
    f1 = fit_alignment(p, t, "ransac")
    f2 = fit_alignment(p * 1000, t * 1000, "ransac")  # same data in other units
    assert f1.num_inliers == f2.num_inliers == len(p)
    assert f2.shift == pytest.approx(700, rel=1e-6)


def test_least_squares_and_none():
    p, t, _ = _data(outliers=0.0, noise=0.0)
    ls = fit_alignment(p, t, "least_squares")
    assert ls.scale == pytest.approx(2.5) and ls.shift == pytest.approx(0.7)
    none = fit_alignment(p, t, "none")
    assert (none.scale, none.shift) == (1.0, 0.0)
    with pytest.raises(ValueError):
        fit_alignment(p, t, "icp")


@pytest.mark.parametrize("method", ["ransac", "least_squares"])
def test_fallbacks_never_crash(method):
    p, t, _ = _data(n=5, outliers=0)
    with pytest.warns(AlignmentWarning, match="too few points"):
        f = fit_alignment(p, t, method)
    assert f.fallback and f.shift == 0 and f.scale == pytest.approx(np.mean(t) / np.mean(p))
    with pytest.warns(AlignmentWarning):
        f = fit_alignment(np.full(50, 3.0), np.linspace(1, 2, 50), method)  # constant prediction
    assert f.fallback and f.scale == pytest.approx(1.5 / 3.0)
    with pytest.warns(AlignmentWarning):
        f = fit_alignment(np.linspace(1, 2, 50), np.linspace(2, 1, 50) + 5, method)  # negative slope
    assert f.fallback and f.scale > 0
    with pytest.warns(AlignmentWarning):
        f = fit_alignment(np.zeros(0), np.zeros(0), method)
    assert (f.scale, f.shift) == (1.0, 0.0)


def test_align_depth_maps():
    rng = np.random.default_rng(1)
    pred = rng.uniform(0.2, 1.0, (40, 50)).astype(np.float32)
    gt = 3.0 * pred + 0.5
    sparse = np.zeros_like(gt)
    m = rng.random(gt.shape) < 0.1
    sparse[m] = gt[m]
    aligned, fit = align_depth(pred, sparse)
    np.testing.assert_allclose(aligned, gt, rtol=1e-4)
    assert fit.num_points == m.sum()
    with pytest.raises(ValueError):
        align_depth(pred, sparse[:10])
