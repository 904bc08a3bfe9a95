"""Known answers for the protocol building blocks (no dataset needed)."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from murre.benchmarks import cull_frustum, densify_mesh, obb_crop, project_lidar, radius_downsample, render_depth, rmse_frame, voxel_downsample
from murre.benchmarks.dtu import DTUGroundTruth, cull_dtu, dilate_mask, dtu_chamfer
from murre.benchmarks.scannet import scannet_prf
from murre.benchmarks.waymo import frame_errors, scale_intrinsics
from murre.evaluation import Geometry, mesh_metrics, nn_distances
from tests.helpers.benchmarks import box_room, grid_plane, look_at


def _naive_radius_downsample(P, r, seed):
    Q = P[np.random.default_rng(seed).permutation(len(P))]
    tree = cKDTree(Q)
    alive = np.ones(len(Q), bool)
    for i in range(len(Q)):
        if alive[i]:
            alive[tree.query_ball_point(Q[i], r)] = False
            alive[i] = True
    return Q[alive]


def test_radius_downsample_matches_the_sequential_rule():
    P = np.random.default_rng(1).random((1500, 3)) * [2, 2, 0.3]
    for seed in (0, 5):
        np.testing.assert_array_equal(radius_downsample(P, 0.08, seed), _naive_radius_downsample(P, 0.08, seed))
    D = radius_downsample(P, 0.08, 0)
    assert cKDTree(D).query(D, k=2)[0][:, 1].min() > 0.08  # survivors are farther apart than the radius


def test_densify_mesh_counts_and_density():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]])
    S = densify_mesh(V, np.array([[0, 1, 2]]), 0.2)
    # 3 vertices + grid (i+.5)/5, (j+.5)/5 with a sum < 1: 4+3+2+1 points
    assert len(S) == 13 and np.all(S[:, :2].sum(1) <= 1 + 1e-12)
    big = grid_plane(0, 10, 0, 10, 1.0)
    S = densify_mesh(big.vertices, big.faces, 0.2)
    d = cKDTree(S).query(grid_plane(0.1, 9.9, 0.1, 9.9, 0.05).vertices)[0]
    assert d.max() < 0.2  # no hole larger than the density
    assert len(densify_mesh(V, np.array([[0, 1, 1]]), 0.2)) == 3  # degenerate triangle: vertices only


def _gt(points, plane=(0, 0, 1, 5.0), bb=((-30, -30, -10), (30, 30, 10)), res=1.0, obs=None):
    bb = np.array(bb, np.float64)
    shape = tuple(int(v) for v in np.rint((bb[1] - bb[0]) / res).astype(int) + 1)
    return DTUGroundTruth(np.ones(shape, bool) if obs is None else obs, bb, res, np.array(plane, np.float64), points)


def test_dtu_chamfer_plane_shift_is_exact_and_caps_drop():
    gt = _gt(grid_plane(-10, 10, -10, 10, 0.25).vertices)
    for d in (0.5, 3.0):
        pred = grid_plane(-10, 10, -10, 10, 0.25, z=d).vertices
        m = dtu_chamfer(pred, gt)
        assert m["accuracy"] == pytest.approx(d) and m["completeness"] == pytest.approx(d)
        assert m["chamfer"] == pytest.approx(d)
    # distances >= 20 mm are dropped, not clipped
    gt_tall = _gt(gt.points, bb=((-30, -30, -10), (30, 30, 40)))
    pred = np.concatenate([grid_plane(-10, 10, -10, 10, 0.25, z=1.0).vertices, [[0, 0, 25.0], [0, 0, 28.0]]])
    m = dtu_chamfer(pred, gt_tall)
    assert m["accuracy"] == pytest.approx(1.0) and m["acc_inlier_frac"] < 1
    # GT below the ground plane is not used for completeness
    gt2 = _gt(np.concatenate([gt.points, [[0, 0, -8.0]]]))
    assert dtu_chamfer(grid_plane(-10, 10, -10, 10, 0.25, z=1.0).vertices, gt2)["completeness"] == pytest.approx(1.0)


def test_dtu_observation_mask_filters_accuracy_only():
    bb = ((-30, -30, -10), (30, 30, 10))
    obs = np.ones((61, 61, 21), bool)
    obs[35:] = False  # x > 5 mm unobserved
    gt = _gt(grid_plane(-10, 10, -10, 10, 0.25).vertices, bb=bb, obs=obs)
    pred = np.concatenate([grid_plane(-10, 10, -10, 10, 0.25, z=1.0).vertices,
                           grid_plane(6, 10, -10, 10, 0.25, z=6.0).vertices])  # junk in the unobserved part
    m = dtu_chamfer(pred, gt)
    assert m["accuracy"] == pytest.approx(1.0)  # junk not counted
    assert m["num_in_obs"] < m["num_in_bb"]


def test_dtu_cull_keeps_outside_image_and_drops_outside_mask():
    K = np.array([[100.0, 0, 49.5], [0, 100, 49.5], [0, 0, 1]])
    from murre.evaluation.common import NpzCameras

    c2w = look_at((0, 0, 10.0), (0, 0, 0), up=(0, 1, 0))
    W = np.eye(4)
    W[:3, :4] = K @ np.linalg.inv(c2w)[:3, :4]
    cams = NpzCameras([W], [np.eye(4)])
    mask = np.zeros((100, 100), bool)
    mask[40:60, 40:60] = True
    V = np.array([[0, 0, 0], [3.0, 0, 0], [100.0, 0, 0]])  # in mask / in image, off mask / outside image
    out = cull_dtu(Geometry(V, None), cams, [mask])
    np.testing.assert_allclose(out.vertices, V[[0, 2]])
    assert dilate_mask(mask, 12).sum() > mask.sum()
    assert dilate_mask(np.pad(np.ones((1, 1), bool), 20), 12).sum() == sum(1 for x in range(-12, 13)
                                                                          for y in range(-12, 13) if x * x + y * y <= 144)


def test_frustum_cull_and_obb_crop():
    room = box_room((0, 0, 0), (4, 3, 2.5), 0.5)
    c2w = look_at((2, 1.5, 1.25), (4, 1.5, 1.25))  # looks at the +x wall only
    cam = (1200, 680, 600.0, 600.0, 599.5, 339.5)
    culled = cull_frustum(room, c2w[None], cam)
    kept = room.vertices[np.unique(culled.faces)]
    assert len(culled.faces) < len(room.faces) and kept[:, 0].max() == 4.0 and kept[:, 0].min() > 0.5
    # obb crop: a floater outside the 5 %-enlarged GT box goes, the rest stays
    floater = grid_plane(6, 7, 0, 1, 0.5, z=1.0)
    rec = Geometry(np.concatenate([room.vertices, floater.vertices]),
                   np.concatenate([room.faces, floater.faces + len(room.vertices)]))
    for method in ("trimesh", "minimal_approx", "aabb", "pca"):
        cropped = obb_crop(rec, room.vertices, 1.05, method)
        assert len(cropped.faces) == len(room.faces)


def test_voxel_downsample_matches_open3d():
    import open3d as o3d

    P = np.random.default_rng(0).random((5000, 3)) * 0.3
    ours = voxel_downsample(P, 0.02)
    ref = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P)).voxel_down_sample(0.02).points)
    assert len(ours) == len(ref)
    assert nn_distances(ours, ref).max() < 1e-9


def test_scannet_prf_shifted_plane():
    a = grid_plane(0, 1, 0, 1, 0.02).vertices
    for d, f in ((0.03, 1.0), (0.07, 0.0)):
        m = scannet_prf(a + [0, 0, d], a)
        assert m["fscore"] == f and m["accuracy"] == pytest.approx(d, rel=1e-6)
    assert mesh_metrics(a, a + [0, 0, 0.03], 0.05)["fscore"] == 1.0


def test_render_depth_of_a_plane():
    plane = grid_plane(-5, 5, -5, 5, 1.0, z=0.0)
    K = np.array([[50.0, 0, 31.5], [0, 50, 23.5], [0, 0, 1]])
    c2w = look_at((0.3, -0.2, 4.0), (0.3, -0.2, 0.0), up=(0, 1, 0))
    d = render_depth(plane, K, c2w, 64, 48)
    np.testing.assert_allclose(d, 4.0, atol=1e-4)
    # seen from behind with back-face culling: the plane's normal is +z, so from z < 0 it is a back face
    c2w_b = look_at((0, 0, -4.0), (0, 0, 0), up=(0, 1, 0))
    assert (render_depth(plane, K, c2w_b, 64, 48) > 0).all()
    assert (render_depth(plane, K, c2w_b, 64, 48, cull_backfaces=True) == 0).all()


def test_project_lidar_and_rmse_clip():
    K = np.array([[10.0, 0, 4.5], [0, 10, 3.5], [0, 0, 1]])
    pts_cam = np.array([[0, 0, 5.0], [0.01, 0.01, 6.0], [0, 0, -3.0], [100, 0, 1.0]])
    T = np.eye(4)  # camera = ego frame, OpenCV axes
    depth = project_lidar(pts_cam, T, K, 10, 8)
    assert depth[3, 4] == 5.0 and (depth > 0).sum() == 1  # nearest wins, behind / outside dropped
    assert project_lidar(pts_cam, T, K, 10, 8, pixel="round")[4, 5] == 5.0
    gt = np.zeros((2, 2))
    gt[0, 0], gt[1, 1] = 10.0, 90.0
    pred = np.array([[11.0, 3.0], [3.0, 200.0]])  # clipped to 80 -> errors 1 and -10
    assert rmse_frame(pred, gt) == pytest.approx(np.sqrt((1 + 100) / 2))
    assert rmse_frame(pred, gt, gt_max_depth=80) == pytest.approx(1.0)
    assert np.isnan(rmse_frame(pred, np.zeros((2, 2))))
    assert frame_errors(pred, gt, clip=None).tolist() == [1.0, 110.0]
    Ks = scale_intrinsics(K, (10, 8), (5, 4))
    assert Ks[0, 0] == 5 and Ks[0, 2] == pytest.approx((4.5 + 0.5) / 2 - 0.5)
