"""Detector-free SfM for known cameras (sfm.matcher=dense | loftr) and the known-pose SIFT defaults."""
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from murre.depth.sparse import load_view_points, sparse_path
from murre.scene import KnownView, colmap_to_opencv_K, read_model, write_known_model
from murre.scene.synthetic import SyntheticSceneConfig, generate_scene
from murre.sfm import SfmError, SfmOptions, run_sfm
from murre.sfm.correspondences import PairMatches, assemble, grid_points
from murre.sfm.dense import DenseOptions, _sgbm, auto_grid_step, lr_check, pair_angles, rectify_pair, sample_disparity, select_pairs
from murre.sfm.features import resolve_sift_settings
from murre.sfm.learned import LearnedMatcherError, LoftrOptions, find_weights, loftr_grid
from murre.sfm.reconstruction import triangulate_known

REPO = Path(__file__).resolve().parents[1]


def _look_at(center, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """world-to-camera 3x4 (OpenCV axes), written out here independently of murre.scene.synthetic."""
    z = np.asarray(target, float) - center
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return np.hstack([R, (-R @ center)[:, None]])


def _ring(n: int, radius: float = 4.0, step_deg: float = 12.0, height: float = 1.5) -> np.ndarray:
    a = np.deg2rad(step_deg) * np.arange(n)
    return np.stack([_look_at(np.array([radius * np.cos(t), radius * np.sin(t), height]), np.zeros(3)) for t in a])


# ------------------------------------------------------------------------------------ geometry of pairs
def test_pair_selection_prefers_neighbours_in_angle():
    poses = _ring(10, step_deg=12.0)  # consecutive views 12 deg apart around the origin
    tri, view = pair_angles(poses)
    # all optical axes meet at the origin: the angle the baseline subtends there, and between the axes,
    # is the angle between the two camera centres seen from the origin
    c0, c1 = np.array([4.0, 0, 1.5]), np.array([4 * np.cos(np.deg2rad(12)), 4 * np.sin(np.deg2rad(12)), 1.5])
    expected = np.degrees(np.arccos(c0 @ c1 / (c0 @ c0)))
    np.testing.assert_allclose([tri[0, 1], view[0, 1]], [expected, expected], atol=1e-6)
    pairs = select_pairs(poses, num_neighbors=2, min_angle_deg=5, max_angle_deg=30)
    for i in range(10):
        partners = {j for p in pairs for j in p if i in p and j != i}
        assert partners and all(abs(i - j) in (1, 2) for j in partners)  # 12 or 24 deg away, never 36+
    assert all(5 <= tri[i, j] <= 30 for i, j in pairs)
    # a parallel rig (axes never meet): the fixation depth falls back to 5 x the nearest baseline, so
    # neighbours 0.3 apart are ~11 deg apart at 1.5 and get paired
    from murre.sfm.dense import fixation_depths

    rig = np.stack([np.hstack([np.eye(3), [[-0.3 * k], [0.0], [0.0]]]) for k in range(5)])
    np.testing.assert_allclose(fixation_depths(rig), 1.5)
    assert (0, 1) in select_pairs(rig, num_neighbors=1)
    # nothing to pair: all cameras at one spot, or all views too far apart
    assert select_pairs(np.stack([_look_at(np.array([4.0, 0, 1.5]), np.zeros(3))] * 3)) == []
    assert select_pairs(_ring(4, step_deg=90.0), max_angle_deg=40) == []


@pytest.mark.parametrize("model", ["PINHOLE", "SIMPLE_RADIAL", "OPENCV"])
def test_rectification_puts_matches_on_one_row(model):
    """A 3D point seen by both views lands on the same rectified row, at u1 - u2 = f b / Z + cx1 - cx2 with Z
    its depth along the common axis; rectified -> original -> rectified is the identity (with distortion)."""
    rng = np.random.default_rng(0)
    params = {"PINHOLE": [300, 310, 160, 120], "SIMPLE_RADIAL": [300, 160, 120, -0.05],
              "OPENCV": [300, 305, 160, 120, -0.04, 0.01, 0.001, -0.002]}[model]
    cam = pycolmap.Camera(model=model, width=320, height=240, params=params)
    P1 = _look_at(np.array([4.0, 0.0, 1.5]), np.array([0.1, 0.0, 0.0]))
    P2 = _look_at(np.array([3.6, 1.4, 2.0]), np.array([0.0, 0.1, 0.2]))
    r = rectify_pair(cam, P1, cam, P2, max_image_size=512)
    assert r is not None and max(r.width, r.height) <= 512
    X = rng.uniform(-0.6, 0.6, (300, 3))
    uvs = []
    for k, P in enumerate((P1, P2)):
        Xc = X @ P[:, :3].T + P[:, 3]
        xy = cam.img_from_cam(Xc)
        uv = r.to_rect(k, cam, xy)
        np.testing.assert_allclose(r.from_rect(k, cam, uv), xy, atol=1e-6)
        uvs.append(uv)
    np.testing.assert_allclose(uvs[0][:, 1], uvs[1][:, 1], atol=1e-6)
    C1, C2 = -P1[:, :3].T @ P1[:, 3], -P2[:, :3].T @ P2[:, 3]
    b = np.linalg.norm(C2 - C1)
    x_axis = (C2 - C1) / b
    mean_axis = P1[2, :3] + P2[2, :3]
    z_axis = mean_axis - x_axis * (mean_axis @ x_axis)
    z_axis /= np.linalg.norm(z_axis)
    Z = (X - C1) @ z_axis
    np.testing.assert_allclose(uvs[0][:, 0] - uvs[1][:, 0], r.f * b / Z + r.cx[0] - r.cx[1], atol=1e-6)
    # the remap tables agree with the point mapping (OpenCV convention: integer pixel centres)
    mx, my = r.maps(0, cam)
    j, i = 57, 101
    np.testing.assert_allclose([mx[j, i] + 0.5, my[j, i] + 0.5], r.from_rect(0, cam, np.array([[i + 0.5, j + 0.5]]))[0],
                               atol=1e-3)


def test_degenerate_pairs_are_refused():
    cam = pycolmap.Camera(model="PINHOLE", width=320, height=240, params=[300, 300, 160, 120])
    P = _look_at(np.array([4.0, 0.0, 1.5]), np.zeros(3))
    assert rectify_pair(cam, P, cam, P) is None  # no baseline
    P_fwd = P.copy()
    P_fwd[:, 3] -= P[:, :3] @ (0.5 * P[2, :3])  # moved along its optical axis: the epipole is in the image
    assert rectify_pair(cam, P, cam, P_fwd) is None


# -------------------------------------------------------------------------------------------- stereo
def _texture(h, w, seed=0):
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur((rng.random((h, w)) * 255).astype(np.uint8), (0, 0), 1.0)


@pytest.mark.parametrize("d_true, lo, num", [(20, 0, 64), (-30, -64, 128), (100, 90, 32), (-150, -160, 32)])
def test_sgbm_recovers_known_disparities_of_any_sign(d_true, lo, num):
    tex = _texture(120, 900)
    w = 300
    left = tex[:, 300:300 + w]
    right = tex[:, 300 + d_true:300 + d_true + w]  # right[x] = left[x + d]: x_right = x_left - d
    d = _sgbm(left.copy(), right.copy(), lo, num, DenseOptions())
    assert np.isfinite(d).mean() > 0.8 * (w - abs(d_true)) / w  # the overlapping columns
    assert abs(np.nanmedian(d) - d_true) < 0.1


def test_disparity_range_drops_small_islands_only():
    from murre.sfm.dense import disparity_range

    rng = np.random.default_rng(0)
    body = rng.uniform(-200, -40, 9200)
    island = rng.uniform(330, 370, 800)  # 8 % far from the body: a repeated-texture false match
    lo, num = disparity_range(np.r_[body, island], width=500)
    assert -230 < lo < -200 and -40 < lo + num < 0  # body +- 10 % and 8 px
    background = rng.uniform(330, 370, 4000)  # 30 %: a real second surface, kept
    lo, num = disparity_range(np.r_[body, background], width=500)
    assert lo < -200 and lo + num > 370


def test_left_right_check_drops_inconsistent_pixels():
    dl = np.full((1, 8), 2.0)
    dr = np.full((1, 8), 2.0)
    dl[0, 5] = 3.0  # pixel 5 -> right pixel 2, whose disparity (2) is 1 off: kept at max_diff 1
    dl[0, 6] = 4.5  # -> right pixel 1.5 -> 2 (rounded), 2.5 off: dropped
    dl[0, 1] = 2.0  # -> right pixel -1: outside, dropped
    out = lr_check(dl, dr, -1.0, 1.0)
    assert np.isnan(out[0, [0, 1, 6]]).all()
    np.testing.assert_array_equal(out[0, [2, 3, 4, 5, 7]], [2, 2, 2, 3, 2])


def test_disparity_sampling_is_bilinear_and_refuses_edges():
    d = np.array([[1.0, 2.0, 9.0], [3.0, 4.0, 9.0], [np.nan, 4.0, 4.0]])
    uv = np.array([[0.5 + 0.25, 0.5 + 0.5], [1.5 + 0.5, 0.5], [0.5, 1.5 + 0.2], [-3.0, 0.5]])
    out = sample_disparity(d, uv, max_spread=3.5)
    # (x, y) = (0.25, 0.5) in index coordinates: mean of rows 1-2/3-4 at x = 0.25
    np.testing.assert_allclose(out[0], 0.5 * (1.25 + 3.25))
    assert np.isnan(out[1])  # between 2 and 9: a disparity jump (spread 7)
    assert np.isnan(sample_disparity(d, uv[:1], max_spread=2.5)[0])  # spread 3 > 2.5
    assert np.isnan(out[2])  # a NaN neighbour
    assert np.isnan(out[3])  # outside


# ----------------------------------------------------------------------------------- to the database
def test_assemble_shares_grid_keypoints_between_pairs():
    grids = {1: grid_points(40, 20, 10), 2: grid_points(40, 20, 10), 3: grid_points(40, 20, 10)}
    np.testing.assert_allclose(grids[1][:5], [[5, 5], [15, 5], [25, 5], [35, 5], [5, 15]])
    pms = [PairMatches(1, 2, np.array([0, 5]), np.array([[1.0, 1.0], [2.0, 2.0]])),
           PairMatches(1, 3, np.array([5]), np.array([[3.0, 3.0]])),
           PairMatches(3, 2, np.array([7]), np.array([[4.0, 4.0]]))]
    kp, m = assemble(grids, pms)
    # image 1: its grid points 0 and 5 (used); image 2: the two positions from pair 1-2, then 3-2's;
    # image 3: its grid point 7, then the position from pair 1-3
    np.testing.assert_allclose(kp[1], [[5, 5], [15, 15]])  # grid index 5: row 1, column 1
    np.testing.assert_allclose(kp[2], [[1, 1], [2, 2], [4, 4]])
    np.testing.assert_allclose(kp[3], [[35, 15], [3, 3]])
    np.testing.assert_array_equal(m[(1, 2)], [[0, 0], [1, 1]])
    np.testing.assert_array_equal(m[(1, 3)], [[1, 1]])  # the same keypoint 1 of image 1 as in pair 1-2
    np.testing.assert_array_equal(m[(2, 3)], [[2, 0]])  # ordered by image id
    assert m[(1, 2)].dtype == np.uint32 and kp[1].dtype == np.float32


def test_grid_step_auto():
    assert auto_grid_step(640, 480) == 8 and auto_grid_step(384, 384) == 5 and auto_grid_step(1600, 1200) == 20
    assert auto_grid_step(100, 80) == 2 and auto_grid_step(640, 480, 3) == 3


def _pose_error(cam_from_world: np.ndarray, rng, deg: float, shift: float) -> np.ndarray:
    """The camera turned by ``deg`` about a random axis and its centre moved by ``shift`` x its distance from the
    origin in a random direction: a pose as far off as an RGB-D trajectory's."""
    R = cv2.Rodrigues(np.deg2rad(deg) * rng.normal(size=3) / np.sqrt(3))[0] @ cam_from_world[:, :3]
    C = -cam_from_world[:, :3].T @ cam_from_world[:, 3]
    C = C + shift * np.linalg.norm(C) * rng.normal(size=3) / np.sqrt(3)
    return np.hstack([R, (-R @ C)[:, None]])


def test_the_automatic_grid_is_fine_only_where_the_points_are_precise(tmp_path, monkeypatch):
    """grid_step=0: the coarse grid (longest side / 80) is triangulated as a probe; exact poses reproject within
    half of FINE_GRID_MAX_ERROR of the focal length and are matched again on the fine grid (/ 160); poses about
    0.1 deg and 0.5 % off are not (their points reproject over twice the threshold).  The probe's error measure
    is checked against a numpy reprojection of the final model."""
    import murre.sfm.dense
    from murre.sfm.dense import FINE_GRID_MAX_ERROR
    from murre.sfm.reconstruction import mean_angular_error

    syn = generate_scene(tmp_path / "s", SyntheticSceneConfig(seed=3, kind="object", num_views=6, arc_deg=90,
                                                              write_known_cameras=True))
    coarse, fine = 4, 2  # 320x240 images: 320 / 80, 320 / 160
    exact = run_sfm(syn.root, SfmOptions(matcher="dense"), log=lambda s: None)
    st = exact.summary["stages"]["matching"]["stats"]
    assert st["grid_probe"]["refined"] and st["grid_probe"]["coarse_grid_step"] == [coarse, coarse]
    assert st["grid_step"] == [fine, fine] and st["grid_probe"]["mean_angular_error"] < FINE_GRID_MAX_ERROR / 2
    # mean_angular_error: the mean over points of their mean reprojection error, over the focal length (numpy)
    rec = exact.reconstruction
    err_sum, n_obs = {}, {}  # per point: its observations' reprojection errors (pinhole K, image by image)
    xyz = {i: p.xyz for i, p in rec.points3D.items()}
    for im in (rec.images[i] for i in rec.reg_image_ids()):
        obs = [(q.point3D_id, *q.xy) for q in im.points2D if q.has_point3D()]
        pid = np.array([o[0] for o in obs], np.int64)
        xy = np.array([o[1:] for o in obs])
        X = np.array([xyz[i] for i in pid.tolist()])
        x = (np.c_[X, np.ones(len(X))] @ im.cam_from_world().matrix().T) @ im.camera.calibration_matrix().T
        e = np.linalg.norm(x[:, :2] / x[:, 2:] - xy, axis=1)
        for i, ei in zip(pid.tolist(), e.tolist()):
            err_sum[i] = err_sum.get(i, 0.0) + ei
            n_obs[i] = n_obs.get(i, 0) + 1
    per_point = [err_sum[i] / n_obs[i] for i in err_sum]
    assert len(per_point) == rec.num_points3D()
    focal = np.median([rec.images[i].camera.mean_focal_length() for i in rec.reg_image_ids()])
    assert mean_angular_error(rec) == pytest.approx(np.mean(per_point) / focal, rel=1e-6, abs=1e-12)

    noisy = tmp_path / "noisy"
    (noisy / "images").mkdir(parents=True)
    views, rng = [], np.random.default_rng(0)
    for v in syn.views:
        (noisy / "images" / v.name).write_bytes(syn.image_path(v.name).read_bytes())
        views.append(KnownView(v.name, v.width, v.height, v.K, _pose_error(v.cam_from_world, rng, 0.1, 0.005)))
    write_known_model(noisy, views)
    calls = []
    triangulate = pycolmap.triangulate_points
    monkeypatch.setattr(pycolmap, "triangulate_points", lambda *a, **k: calls.append(1) or triangulate(*a, **k))
    off = run_sfm(noisy, SfmOptions(matcher="dense"), log=lambda s: None)
    monkeypatch.setattr(pycolmap, "triangulate_points", triangulate)
    st_off = off.summary["stages"]["matching"]["stats"]
    # the coarse grid kept: the reconstruction stage's first pass is the probe's triangulation (one COLMAP
    # triangulation in all), and its model is the one a triangulation of its own gives, to the bit
    assert len(calls) == 1 and off.summary["stages"]["reconstruction"]["stats"]["first_pass_reused"]
    own = triangulate_known(read_model(noisy / "sparse" / "0"), off.work_dir / "sfm" / "database.db", noisy / "images",
                            tmp_path / "own", min_angle_deg="auto")
    assert _points(own) == _points(read_model(off.work_dir / "sfm" / "reconstruction")) != []
    assert "first_pass_reused" not in exact.summary["stages"]["reconstruction"]["stats"]  # refined: another database
    print(f"\nprobe error / focal: exact {st['grid_probe']['mean_angular_error']:.2g}, "
          f"poses off {st_off['grid_probe']['mean_angular_error']:.2g}")
    assert not st_off["grid_probe"]["refined"] and st_off["grid_step"] == [coarse, coarse]
    assert st_off["grid_probe"]["mean_angular_error"] > 2 * FINE_GRID_MAX_ERROR
    # the rule is part of the matching stage's fingerprint; an explicit step has no probe
    again = run_sfm(noisy, SfmOptions(matcher="dense"), log=lambda s: None)
    assert again.summary["stages"]["matching"].get("cached")
    monkeypatch.setattr(murre.sfm.dense, "FINE_GRID_MAX_ERROR", 2 * FINE_GRID_MAX_ERROR)
    assert not run_sfm(noisy, SfmOptions(matcher="dense"), log=lambda s: None).summary["stages"]["matching"].get("cached")
    fixed = run_sfm(noisy, SfmOptions(matcher="dense", dense=DenseOptions(grid_step=coarse)), log=lambda s: None)
    assert "grid_probe" not in fixed.summary["stages"]["matching"]["stats"]
    assert fixed.summary["stages"]["matching"]["stats"]["grid_step"] == [coarse, coarse]


def _points(rec) -> list:
    """A model's points as (track, xyz), sorted: equal lists are the same points to the bit."""
    return sorted((tuple((e.image_id, e.point2D_idx) for e in p.track.elements), tuple(p.xyz))
                  for p in rec.points3D.values())


def test_the_probe_serves_only_the_first_pass_of_its_own_settings():
    from murre.sfm.detector_free import PROBE_MIN_ANGLE, PROBE_TWO_VIEW_TRACKS
    from murre.sfm.reconstruction import Triangulation

    probe = Triangulation(object(), PROBE_TWO_VIEW_TRACKS, PROBE_MIN_ANGLE)
    assert probe.serves(True, "auto") and probe.serves(True, 1.5)  # the defaults' first pass: COLMAP's 1.5 deg
    assert not probe.serves(False, "auto") and not probe.serves(True, 5) and not probe.serves(True, 2.0)
    assert not Triangulation(None, True, 1.5).serves(True, "auto")


# ------------------------------------------------------------------------------------- end to end
def _gt_rel_errors(syn, res) -> tuple[np.ndarray, float]:
    rel, px = [], []
    for v in syn.views:
        vp = load_view_points(sparse_path(res.work_dir, v.name))
        d, m = vp.rasterize()
        g = syn.load_depth(v.name)
        m &= g > 0
        rel.append(np.abs(d[m] - g[m]) / g[m])
        px.append(m.sum())
    return np.concatenate(rel), float(np.mean(px))


@pytest.fixture(scope="module")
def synthetic_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("dense_syn")
    return generate_scene(root, SyntheticSceneConfig(seed=3, kind="object", num_views=6, arc_deg=150,
                                                     write_known_cameras=True))


def test_dense_mode_on_synthetic(synthetic_scene):
    syn = synthetic_scene
    res = run_sfm(syn.root, SfmOptions(matcher="dense"), work_dir=syn.root / "w_dense", log=lambda s: None)
    s = res.summary
    assert s["matcher"] == "dense" and s["mode"] == "triangulation from known poses"
    st = s["stages"]["matching"]["stats"]
    assert st["pairs"] >= 5 and st["verified_matches"] > 0.95 * st["matches"]  # all on their epipolar lines
    rel, px = _gt_rel_errors(syn, res)
    print(f"\nsynthetic dense: {px:.0f} px/view, rel. error median {100 * np.median(rel):.3f} %, "
          f"p99 {100 * np.percentile(rel, 99):.2f} %, > 5 %: {100 * np.mean(rel > 0.05):.2f} %")
    assert st["grid_probe"]["refined"] and st["grid_step"] == [2, 2]  # exact poses: the fine grid (320 / 160)
    assert px > 2000
    assert np.median(rel) < 0.005 and np.mean(rel > 0.05) < 0.01
    rec = res.reconstruction
    assert max(p.track.length() for p in rec.points3D.values()) >= 3  # shared grid keypoints chain pairs
    again = run_sfm(syn.root, SfmOptions(matcher="dense"), work_dir=syn.root / "w_dense", log=lambda s: None)
    assert all(v.get("cached") for v in again.summary["stages"].values())
    assert again.summary["stages"]["matching"]["stats"] == st
    # sfm.min_triangulation_angle: only the triangulation re-runs, and every point left is seen from two
    # camera centres at least that far apart (ray angles computed here from the centres and the points)
    steep = run_sfm(syn.root, SfmOptions(matcher="dense", min_triangulation_angle=35.0), work_dir=syn.root / "w_dense",
                    log=lambda s: None)
    stages = steep.summary["stages"]
    assert stages["matching"].get("cached") and not stages["reconstruction"].get("cached")
    centres = {i: -im.cam_from_world().rotation.matrix().T @ im.cam_from_world().translation
               for i, im in steep.reconstruction.images.items()}

    def max_ray_angle(p) -> float:
        rays = [centres[e.image_id] - p.xyz for e in p.track.elements]
        rays = np.array([r / np.linalg.norm(r) for r in rays])
        return float(np.degrees(np.arccos(np.clip(rays @ rays.T, -1, 1))).max())

    angles = [max_ray_angle(p) for p in steep.reconstruction.points3D.values()]
    assert angles and min(angles) >= 35.0 - 1e-3
    assert max_ray_angle(min(rec.points3D.values(), key=max_ray_angle)) < 35.0  # the default keeps such points
    assert 0 < len(angles) < s["reconstruction"]["points"]
    with pytest.raises(ValueError, match="min_triangulation_angle"):
        SfmOptions(min_triangulation_angle=90).validate()
    # a dense option re-runs the matching, not the (feature-free) database seeding
    other = run_sfm(syn.root, SfmOptions(matcher="dense", dense=DenseOptions(grid_step=8)), work_dir=syn.root / "w_dense",
                    log=lambda s: None)
    assert other.summary["stages"]["features"].get("cached") and not other.summary["stages"]["matching"].get("cached")
    assert other.summary["reconstruction"]["points"] < s["reconstruction"]["points"]


def test_dense_mode_with_distorted_cameras(tmp_path):
    """Images rendered pinhole and warped with radial distortion, declared SIMPLE_RADIAL: the dense matcher
    rectifies through the distortion, and the undistorted model's sparse depth still matches the GT."""
    syn = generate_scene(tmp_path / "src", SyntheticSceneConfig(seed=3, kind="object", num_views=4, arc_deg=100))
    scene = tmp_path / "scene"
    (scene / "images").mkdir(parents=True)
    k1 = -0.08
    views = []
    for v in syn.views:
        Kcv = colmap_to_opencv_K(v.K)
        gy, gx = np.mgrid[0:v.height, 0:v.width].astype(np.float32)
        pts = np.stack([gx.ravel(), gy.ravel()], 1)[:, None, :]
        und = cv2.undistortPoints(pts, Kcv, np.array([k1, 0, 0, 0.0]), P=Kcv).reshape(v.height, v.width, 2)
        img = cv2.imread(str(syn.image_path(v.name)))
        cv2.imwrite(str(scene / "images" / v.name),
                    cv2.remap(img, und[..., 0], und[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT))
        views.append(KnownView(v.name, v.width, v.height, v.K, v.cam_from_world, camera_model="SIMPLE_RADIAL",
                               camera_params=np.array([v.K[0, 0], v.K[0, 2], v.K[1, 2], k1])))
    write_known_model(scene, views)
    res = run_sfm(scene, SfmOptions(matcher="dense"), log=lambda s: None)
    assert res.summary["undistorted"]
    rec = res.reconstruction
    zs, gts = [], []
    for v in syn.views:
        img = next(im for im in rec.images.values() if im.name == v.name)
        X = np.array([rec.points3D[p.point3D_id].xyz for p in img.points2D if p.has_point3D()])
        Xc = X @ v.cam_from_world[:, :3].T + v.cam_from_world[:, 3]
        uv = Xc[:, :2] / Xc[:, 2:] * np.diag(v.K)[:2] + v.K[:2, 2]
        c, r = np.floor(uv).astype(int).T
        ok = (c >= 0) & (c < v.width) & (r >= 0) & (r < v.height)
        g = syn.load_depth(v.name)[r[ok], c[ok]]
        zs.append(Xc[ok, 2][g > 0]), gts.append(g[g > 0])
    z, g = np.concatenate(zs), np.concatenate(gts)
    assert len(z) > 2000 and np.median(np.abs(z - g) / g) < 0.01


def test_detector_free_matchers_need_known_poses(tmp_path):
    syn = generate_scene(tmp_path / "s", SyntheticSceneConfig(seed=5, kind="object", num_views=3, width=96, height=64))
    for m in ("dense", "loftr"):
        with pytest.raises(SfmError, match=f"matcher={m} needs known cameras"):
            run_sfm(syn.root, SfmOptions(matcher=m), log=lambda s: None)
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "run_sfm.py"), str(syn.root), "sfm.matcher=dense"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.startswith("error:") and len(r.stderr.strip().splitlines()) == 1 and "known cameras" in r.stderr
    # known cameras but no LoFTR weights named: one line too, before any matching
    known = generate_scene(tmp_path / "k", SyntheticSceneConfig(seed=5, kind="object", num_views=3, width=96, height=64,
                                                               write_known_cameras=True))
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "run_sfm.py"), str(known.root), "sfm.matcher=loftr"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "sfm.loftr.weights" in r.stderr


# --------------------------------------------------------------------------------- learned (LoFTR)
FAKE_KORNIA = '''
"""A stand-in for kornia.feature.LoFTR with kornia's interface: an oracle that returns the exact matches of
the coarse grid of image0, from the test scene's ground truth (set ORACLE before use)."""
import torch

ORACLE = None
CREATED = []


class LoFTR(torch.nn.Module):
    def __init__(self, pretrained="outdoor", config=None):
        super().__init__()
        if pretrained is not None:
            raise AssertionError("murre must never ask kornia for pretrained (downloaded) weights")
        self.coarse = torch.nn.Linear(2, 2)
        CREATED.append(self)

    def forward(self, data):
        k0, k1 = ORACLE(data["image0"][0, 0].numpy(), data["image1"][0, 0].numpy())
        n = len(k0)
        return {"keypoints0": torch.as_tensor(k0, dtype=torch.float32),
                "keypoints1": torch.as_tensor(k1, dtype=torch.float32),
                "confidence": torch.ones(n), "batch_indexes": torch.zeros(n, dtype=torch.long)}
'''


@pytest.fixture
def fake_kornia(tmp_path):
    """A stand-in ``kornia.feature`` first on the path; afterwards no ``kornia`` module is left behind (its own
    monkeypatch, torn down after the test's: a test that set ``sys.modules["kornia"]`` through ``monkeypatch``
    got the stand-in restored, and a later test importing kornia ran on it)."""
    pkg = tmp_path / "fake_kornia" / "kornia"
    (pkg / "feature").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "feature" / "__init__.py").write_text(textwrap.dedent(FAKE_KORNIA))
    with pytest.MonkeyPatch.context() as mp:
        for name in [m for m in sys.modules if m == "kornia" or m.startswith("kornia.")]:
            mp.delitem(sys.modules, name)
        mp.syspath_prepend(str(pkg.parent))
        import kornia.feature as kf

        assert kf.__file__.startswith(str(pkg))
        yield kf
        for name in [m for m in sys.modules if m == "kornia" or m.startswith("kornia.")]:
            del sys.modules[name]  # the stand-in; the context then puts back a real kornia it removed


def _loftr_weights(folder: Path, good: bool = True) -> Path:
    import torch

    folder.mkdir(parents=True, exist_ok=True)
    sd = {"coarse.weight": torch.zeros(2, 2), "coarse.bias": torch.zeros(2)} if good else {"other": torch.zeros(1)}
    torch.save({"state_dict": sd}, folder / "loftr_outdoor.ckpt")
    return folder


def _oracle(syn, max_size):
    """Exact LoFTR-style matches: image0's coarse grid points 8 * (col, row) of the resized image (kornia:
    COLMAP pixel convention), projected with the GT depth and cameras into image1, occlusions removed."""
    views = list(syn.views)
    refs = []
    for v in views:
        g = cv2.imread(str(syn.image_path(v.name)), cv2.IMREAD_GRAYSCALE)
        s = min(1.0, max_size / max(v.width, v.height))
        size = (int(round(v.width * s)), int(round(v.height * s)))
        refs.append(cv2.resize(g, size, interpolation=cv2.INTER_AREA).astype(np.float32) / 255 if s < 1 else g / 255.0)

    def which(img):
        return int(np.argmin([np.abs(r - img).mean() if r.shape == img.shape else np.inf for r in refs]))

    def oracle(img0, img1):
        a, b = views[which(img0)], views[which(img1)]
        sa = np.array([img0.shape[1] / a.width, img0.shape[0] / a.height])
        sb = np.array([img1.shape[1] / b.width, img1.shape[0] / b.height])
        gx, gy = np.meshgrid(np.arange(img0.shape[1] // 8) * 8.0, np.arange(img0.shape[0] // 8) * 8.0)
        k0 = np.stack([gx.ravel(), gy.ravel()], 1)
        xy = k0 / sa
        c, r = np.clip(np.floor(xy).astype(int), 0, [a.width - 1, a.height - 1]).T
        z = syn.load_depth(a.name)[r, c]
        ok = z > 0
        ray = np.c_[(xy - a.K[:2, 2]) / np.diag(a.K)[:2], np.ones(len(xy))] * z[:, None]
        X = (ray - a.cam_from_world[:, 3]) @ a.cam_from_world[:, :3]  # R^T (x - t)
        Xb = X @ b.cam_from_world[:, :3].T + b.cam_from_world[:, 3]
        uv = Xb[:, :2] / Xb[:, 2:] * np.diag(b.K)[:2] + b.K[:2, 2]
        cb, rb = np.floor(uv).astype(int).T
        ok &= (Xb[:, 2] > 0) & (cb >= 0) & (cb < b.width) & (rb >= 0) & (rb < b.height)
        zb = syn.load_depth(b.name)[np.clip(rb, 0, b.height - 1), np.clip(cb, 0, b.width - 1)]
        ok &= np.abs(zb - Xb[:, 2]) < 0.01 * Xb[:, 2]  # visible in image1
        return k0[ok], uv[ok] * sb

    return oracle


def test_loftr_code_path_with_a_stand_in_matcher(synthetic_scene, fake_kornia, tmp_path):
    syn = synthetic_scene
    opts = LoftrOptions(weights=str(_loftr_weights(tmp_path / "weights")), max_image_size=256)
    fake_kornia.ORACLE = _oracle(syn, opts.max_image_size)
    res = run_sfm(syn.root, SfmOptions(matcher="loftr", loftr=opts), work_dir=syn.root / "w_loftr", log=lambda s: None)
    assert res.summary["matcher"] == "loftr"
    assert not fake_kornia.CREATED[-1].training  # eval mode
    rel, px = _gt_rel_errors(syn, res)
    print(f"\nsynthetic loftr stand-in: {px:.0f} px/view, median rel. error {100 * np.median(rel):.3f} %")
    assert px > 300 and np.median(rel) < 0.01  # scaled 320 -> 256: coarse grid of 32 x 24 cells
    # the grid the stand-in matched is the one murre's keypoints sit on (LoFTR's coarse grid, original px)
    g, cols, sx, sy = loftr_grid(320, 240, 256)
    assert cols == 32 and len(g) == 32 * 24 and np.allclose(g[33], [8 / sx, 8 / sy])


def test_loftr_weights_are_local_only(tmp_path, fake_kornia, monkeypatch):
    syn_root = tmp_path / "nowhere"
    with pytest.raises(LearnedMatcherError, match="needs sfm.loftr.weights"):
        from murre.sfm.learned import load_loftr

        load_loftr(LoftrOptions())
    with pytest.raises(LearnedMatcherError, match="does not exist"):
        find_weights(syn_root)
    (tmp_path / "empty").mkdir()
    with pytest.raises(LearnedMatcherError, match="no LoFTR weight file"):
        find_weights(tmp_path / "empty")
    w = _loftr_weights(tmp_path / "two")
    (w / "other.pth").write_bytes(b"x")
    assert find_weights(w).name == "loftr_outdoor.ckpt"  # the one named loftr
    bad = _loftr_weights(tmp_path / "bad", good=False)
    with pytest.raises(LearnedMatcherError, match="not LoFTR weights"):
        load_loftr(LoftrOptions(weights=str(bad)))
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "loftr.ckpt").write_bytes(b"not a checkpoint")
    with pytest.raises(LearnedMatcherError, match="cannot read LoFTR weights"):
        load_loftr(LoftrOptions(weights=str(tmp_path / "junk")))
    # kornia absent: a clear one-line error, not an ImportError traceback
    monkeypatch.setitem(sys.modules, "kornia", None)
    monkeypatch.setitem(sys.modules, "kornia.feature", None)
    with pytest.raises(LearnedMatcherError, match="needs kornia"):
        load_loftr(LoftrOptions(weights=str(w)))


def test_real_kornia_loftr_interface(tmp_path):
    """With kornia installed: the real LoFTR, random weights saved to a local folder, runs through murre's
    loader and matcher (its outputs have the shapes and grid murre relies on)."""
    kf = pytest.importorskip("kornia.feature")
    import torch

    from murre.sfm.learned import load_loftr, loftr_match

    torch.manual_seed(0)
    folder = tmp_path / "w"
    folder.mkdir()
    torch.save({"state_dict": kf.LoFTR(pretrained=None).state_dict()}, folder / "loftr_random.ckpt")
    model = load_loftr(LoftrOptions(weights=str(folder)))
    a = _texture(120, 160, 1)
    idx, xy = loftr_match(model, a, np.roll(a, 4, axis=1), LoftrOptions(max_image_size=160, min_confidence=0.0))
    assert idx.ndim == 1 and xy.shape == (len(idx), 2) and (idx < (160 // 8) * (120 // 8)).all()


# ------------------------------------------------------------------------------ known-pose SIFT
def test_sift_settings_sized_to_the_image_count():
    assert resolve_sift_settings("auto", "auto", "auto", 3, True) == (32768, True, 0.9)
    assert resolve_sift_settings("auto", "auto", "auto", 5, True) == (32768, True, 0.9)
    assert resolve_sift_settings("auto", "auto", "auto", 6, True) == (8192, False, 0.8)
    assert resolve_sift_settings("auto", "auto", "auto", 3, False) == (8192, False, 0.8)  # mapping: COLMAP's
    assert resolve_sift_settings(4096, False, 0.7, 3, True) == (4096, False, 0.7)
    with pytest.raises(ValueError, match="max_num_features"):
        SfmOptions(max_num_features="many").validate()
    with pytest.raises(ValueError, match="verification"):
        SfmOptions(verification="magic").validate()
    with pytest.raises(ValueError, match="max_ratio"):
        SfmOptions(max_ratio=1.5).validate()


def test_two_view_tracks_keep_sparse_view_points(tmp_path):
    """Three wide-baseline views: most points are seen by two views only; COLMAP's default drops them."""
    syn = generate_scene(tmp_path / "s", SyntheticSceneConfig(seed=7, kind="object", num_views=3, arc_deg=105,
                                                              write_known_cameras=True))
    base = dict(max_num_features=8192, affine_shape=False, max_ratio=0.8)
    kept = run_sfm(syn.root, SfmOptions(**base), work_dir=tmp_path / "a", log=lambda s: None)
    dropped = run_sfm(syn.root, SfmOptions(**base, two_view_tracks=False), work_dir=tmp_path / "b", log=lambda s: None)
    n_kept, n_dropped = (r.summary["reconstruction"]["points"] for r in (kept, dropped))
    assert n_kept > 2 * max(n_dropped, 1)
    rel, _ = _gt_rel_errors(syn, kept)
    assert np.median(rel) < 0.01 and np.mean(rel > 0.05) < 0.01  # the extra points are not outliers


def test_dtu_benchmark_triangulates_with_the_dense_matcher():
    """benchmark=dtu reconstructs with sfm.matcher=dense (the paper's detector-free triangulation mode)."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from murre.benchmarks.harness import open_choices, recon_overrides
    from murre.reconstruct import load_config, options_from_config

    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base="1.3"):
        cfg = compose("evaluate", overrides=["benchmark=dtu", "data_root=/data", "scene_root=s", "out_dir=o"])
    plain = OmegaConf.to_container(cfg, resolve=True)
    run = options_from_config(load_config(recon_overrides(plain) + ["scene=/x"]))
    assert run.sfm.matcher == "dense"
    assert "sfm.matcher=dense" in open_choices(plain)["benchmark.recon_overrides"]["note"]
