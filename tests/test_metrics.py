import numpy as np
import pytest

from murre.evaluation import depth_metrics, mesh_metrics, sample_mesh_points


def _plane(n=60, z=0.0):
    g = np.linspace(0, 1, n)
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], 1)


@pytest.mark.parametrize("d", [0.01, 0.05])
def test_plane_vs_shifted_plane(d):
    a, b = _plane(), _plane(z=d)
    m = mesh_metrics(a, b, threshold=d * 1.01)
    assert m["chamfer"] == pytest.approx(d, rel=1e-9)
    assert m["accuracy"] == pytest.approx(d) and m["completeness"] == pytest.approx(d)
    assert m["fscore"] == 1.0
    assert mesh_metrics(a, b, threshold=d * 0.99)["fscore"] == 0.0
    capped = mesh_metrics(a, b, threshold=d, max_distance=d / 2)
    assert capped["chamfer"] == pytest.approx(d / 2)


def test_depth_metrics_known_values():
    gt = np.array([[1.0, 2.0], [4.0, 0.0]])
    pred = np.array([[1.1, 2.0], [2.0, 5.0]])
    m = depth_metrics(pred, gt)
    assert m["num_pixels"] == 3
    assert m["abs_rel"] == pytest.approx((0.1 + 0 + 0.5) / 3)
    assert m["rmse"] == pytest.approx(np.sqrt((0.01 + 0 + 4) / 3))
    assert m["delta1"] == pytest.approx(2 / 3)
    assert m["delta2"] == pytest.approx(2 / 3) and m["delta3"] == pytest.approx(2 / 3)  # ratio 2 > 1.25^3
    assert depth_metrics(pred, gt, mask=np.array([[True, False], [False, False]]))["num_pixels"] == 1
    assert np.isnan(depth_metrics(pred, np.zeros_like(gt))["abs_rel"])


def test_sample_mesh_points_on_surface_and_seeded():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    F = np.array([[0, 1, 2], [0, 1, 3]])
    p = sample_mesh_points((V, F), 1000, seed=1)
    assert np.allclose(np.minimum(np.abs(p[:, 2]), np.abs(p[:, 1])), 0)
    np.testing.assert_array_equal(p, sample_mesh_points((V, F), 1000, seed=1))
