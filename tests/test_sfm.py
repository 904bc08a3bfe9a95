"""SfM stage on generated data: errors, caching, known poses, mapping."""
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from murre.scene import SceneError
from murre.sfm import SfmError, SfmOptions, run_sfm

REPO = Path(__file__).resolve().parents[1]


def _noise_images(scene: Path, n: int, size=(96, 64), seed=0):
    rng = np.random.default_rng(seed)
    (scene / "images").mkdir(parents=True, exist_ok=True)
    for i in range(n):
        img = (rng.random((size[1], size[0], 3)) * 255).astype(np.uint8)
        cv2.imwrite(str(scene / "images" / f"img_{i}.png"), img)


def test_fewer_than_two_images(tmp_path):
    _noise_images(tmp_path, 1)
    with pytest.raises(SfmError, match="at least 2 images"):
        run_sfm(tmp_path, log=lambda s: None)


def test_empty_images_folder(tmp_path):
    (tmp_path / "images").mkdir()
    with pytest.raises(SceneError, match="no images found"):
        run_sfm(tmp_path, log=lambda s: None)


@pytest.mark.parametrize("content", [b"", b"not an image at all"])
def test_unreadable_image_is_named(tmp_path, content):
    _noise_images(tmp_path, 2)
    (tmp_path / "images" / "broken.png").write_bytes(content)
    with pytest.raises(SceneError, match="broken.png"):
        run_sfm(tmp_path, log=lambda s: None)


def test_no_registered_model(tmp_path):
    _noise_images(tmp_path, 3)  # independent noise: nothing matches
    with pytest.raises(SfmError, match="no model|no 3D point"):
        run_sfm(tmp_path, SfmOptions(camera_mode="single"), log=lambda s: None)


def test_cli_errors_are_one_line(tmp_path):
    _noise_images(tmp_path, 1)
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "run_sfm.py"), str(tmp_path)],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().startswith("error:") and len(r.stderr.strip().splitlines()) == 1
    assert "Traceback" not in r.stderr


def test_invalid_options():
    with pytest.raises(ValueError, match="matcher"):
        SfmOptions(matcher="vocab").validate()
    with pytest.raises(ValueError, match="mapper"):
        SfmOptions(mapper="hierarchical").validate()


# ---------------------------------------------------------------- synthetic scenes with ground truth
from murre.core.geometry import apply_similarity, umeyama  # noqa: E402
from murre.depth.sparse import load_view_points, sparse_path  # noqa: E402
from murre.scene import KnownView, colmap_to_opencv_K, views_from_reconstruction, write_known_model  # noqa: E402
from murre.scene.synthetic import SyntheticSceneConfig, generate_scene  # noqa: E402


def _gt_depth_at_points(syn, view_name, rec):
    """GT depth sampled where the view's SfM points project with the GT camera, and the points' z."""
    gt_view = next(v for v in syn.views if v.name == view_name)
    img = next(im for im in rec.images.values() if im.name == view_name)
    ids = [p.point3D_id for p in img.points2D if p.has_point3D()]
    X = np.array([rec.points3D[i].xyz for i in ids])
    T = gt_view.cam_from_world
    Xc = X @ T[:, :3].T + T[:, 3]
    uv = Xc[:, :2] / Xc[:, 2:] * np.diag(gt_view.K)[:2] + gt_view.K[:2, 2]
    col, row = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    ok = (col >= 0) & (col < gt_view.width) & (row >= 0) & (row < gt_view.height)
    gt = syn.load_depth(view_name)[row[ok], col[ok]]
    return Xc[ok, 2], gt


@pytest.fixture(scope="module")
def synthetic_known(tmp_path_factory):
    root = tmp_path_factory.mktemp("syn_known")
    syn = generate_scene(root, SyntheticSceneConfig(seed=3, kind="object", num_views=8, write_known_cameras=True))
    res = run_sfm(root, SfmOptions(), log=lambda s: None)
    return syn, res


def test_known_poses_triangulation_on_synthetic(synthetic_known):
    syn, res = synthetic_known
    rec = res.reconstruction
    assert res.summary["mode"] == "triangulation from known poses"
    assert rec.num_reg_images() == 8 and rec.num_points3D() > 300
    gt = {v.name: v.cam_from_world for v in syn.views}
    for v in views_from_reconstruction(rec):
        np.testing.assert_allclose(v.cam_from_world, gt[v.name], atol=1e-9)  # poses unchanged
    # sparse depth agrees with the ground truth
    rel = []
    for v in syn.views:
        vp = load_view_points(sparse_path(res.work_dir, v.name))
        d, m = vp.rasterize()
        g = syn.load_depth(v.name)
        mm = m & (g > 0)
        rel.append(np.abs(d[mm] - g[mm]) / g[mm])
    assert np.median(np.concatenate(rel)) < 0.01


def test_triangulation_angles_and_the_automatic_threshold(synthetic_known, tmp_path):
    """min_triangulation_angle=auto (the default): the points of a 1.5 deg triangulation whose largest ray angle is
    under a fifth of the scene's median one are dropped (threshold clipped to [1.5, 5] deg).  The angles are
    checked against COLMAP's own calculate_triangulation_angle, the threshold against numpy."""
    import pycolmap

    from murre.scene import load_scene, read_model
    from murre.sfm.reconstruction import point_triangulation_angles, triangulate_known

    syn, res = synthetic_known
    scene = load_scene(syn.root)
    known, db = scene.known_reconstruction(), res.work_dir / "sfm" / "database.db"
    st15, st_auto = {}, {}
    rec15 = triangulate_known(known, db, scene.image_dir, tmp_path / "a", min_angle_deg=1.5, stats=st15)
    ids, ang = point_triangulation_angles(rec15)
    centers = {i: im.projection_center() for i, im in rec15.images.items()}
    for pid, a in list(zip(ids, ang))[::25]:
        p = rec15.points3D[int(pid)]
        els = [e.image_id for e in p.track.elements]
        ref = max(pycolmap.calculate_triangulation_angle(centers[i], centers[j], p.xyz)
                  for k, i in enumerate(els) for j in els[k + 1:])
        assert a == pytest.approx(np.degrees(ref), abs=1e-6)
    assert st15 == {"min_triangulation_angle": 1.5, "median_triangulation_angle": pytest.approx(np.median(ang))}
    # the synthetic ring's points meet at large angles: the threshold is the clip's top, 5 deg
    expected = float(np.clip(0.2 * np.median(ang), 1.5, 5.0))
    auto = triangulate_known(known, db, scene.image_dir, tmp_path / "b", min_angle_deg="auto", stats=st_auto)
    assert st_auto["min_triangulation_angle"] == pytest.approx(expected)
    assert auto.num_points3D() == int((ang >= expected).sum())
    # the default run's record says what the scene got
    rec_stats = res.summary["stages"]["reconstruction"]["stats"]
    assert rec_stats["min_triangulation_angle"] == pytest.approx(expected)
    assert read_model(res.work_dir / "sfm" / "reconstruction").num_points3D() == auto.num_points3D()
    # a scene whose median angle is 7 deg gets 1.5 deg (the clip's bottom), one of 15 deg 3 deg
    from murre.sfm.reconstruction import auto_min_angle
    assert auto_min_angle(np.array([1.0, 7.0, 9.0])) == 1.5 and auto_min_angle(np.full(5, 15.0)) == 3.0
    assert auto_min_angle(np.zeros(0)) == 1.5


def test_a_changed_auto_angle_rule_recomputes_the_triangulation(tmp_path, monkeypatch):
    """The reconstruction stage's fingerprint holds the rule of min_triangulation_angle=auto, not only the word."""
    import murre.sfm.reconstruction

    syn = generate_scene(tmp_path / "s", SyntheticSceneConfig(seed=4, kind="object", num_views=4, arc_deg=90,
                                                              write_known_cameras=True))
    run_sfm(syn.root, SfmOptions(), log=lambda s: None)
    again = run_sfm(syn.root, SfmOptions(), log=lambda s: None)
    assert again.summary["stages"]["reconstruction"].get("cached")
    rule = murre.sfm.reconstruction.AUTO_ANGLE_FRACTION
    monkeypatch.setattr(murre.sfm.reconstruction, "AUTO_ANGLE_FRACTION", rule + 0.1)
    changed = run_sfm(syn.root, SfmOptions(), log=lambda s: None)
    assert not changed.summary["stages"]["reconstruction"].get("cached")
    assert changed.summary["stages"]["matching"].get("cached")
    fixed = run_sfm(syn.root, SfmOptions(min_triangulation_angle=5.0), log=lambda s: None)  # a number: rule not in it
    monkeypatch.setattr(murre.sfm.reconstruction, "AUTO_ANGLE_FRACTION", rule)
    assert not fixed.summary["stages"]["reconstruction"].get("cached")
    assert run_sfm(syn.root, SfmOptions(min_triangulation_angle=5.0), log=lambda s: None).summary["stages"][
        "reconstruction"].get("cached")


def test_summary_and_cache(synthetic_known):
    syn, res = synthetic_known
    s = res.summary
    for key in ("registered_images", "total_images", "points", "mean_track_length", "mean_reprojection_error"):
        assert key in s["reconstruction"]
    assert set(s["stages"]) == {"features", "matching", "reconstruction", "undistortion", "sparse"}
    assert (res.work_dir / "sfm" / "summary.json").exists()
    again = run_sfm(syn.root, SfmOptions(), log=lambda s: None)
    assert all(v.get("cached") for v in again.summary["stages"].values())
    # an interrupted stage (its state entry missing) is redone with everything after it
    import json
    state_p = res.work_dir / "sfm" / "state.json"
    st = json.loads(state_p.read_text())
    del st["stages"]["reconstruction"]
    state_p.write_text(json.dumps(st))
    redo = run_sfm(syn.root, SfmOptions(), log=lambda s: None)
    flags = {k: bool(v.get("cached")) for k, v in redo.summary["stages"].items()}
    assert flags == {"features": True, "matching": True, "reconstruction": False, "undistortion": False,
                     "sparse": False}


def test_unknown_poses_mapping_on_synthetic(tmp_path):
    syn = generate_scene(tmp_path / "s", SyntheticSceneConfig(seed=5, kind="object", num_views=8))
    assert syn.known_model_dir is None
    res = run_sfm(syn.root, SfmOptions(), log=lambda s: None)
    rec = res.reconstruction
    assert res.summary["mode"] == "incremental mapping"
    est = {v.name: v.center for v in views_from_reconstruction(rec)}
    assert len(est) == 8
    gt = {v.name: np.linalg.inv(np.vstack([v.cam_from_world, [0, 0, 0, 1]]))[:3, 3] for v in syn.views}
    names = sorted(est)
    A, B = np.array([est[n] for n in names]), np.array([gt[n] for n in names])
    s, R, t = umeyama(A, B)
    err = np.linalg.norm(apply_similarity(s, R, t, A) - B, axis=1)
    extent = np.linalg.norm(B - B.mean(0), axis=1).mean()
    assert np.median(err) < 0.01 * extent


def test_distorted_known_cameras_are_undistorted(tmp_path):
    """Images rendered pinhole, warped with radial distortion, declared SIMPLE_RADIAL: after triangulation
    and undistortion the model is pinhole and the sparse depth still matches the GT."""
    syn = generate_scene(tmp_path / "src", SyntheticSceneConfig(seed=3, kind="object", num_views=6))
    scene = tmp_path / "scene"
    (scene / "images").mkdir(parents=True)
    k1 = -0.08
    views = []
    for v in syn.views:
        Kcv = colmap_to_opencv_K(v.K)
        f = v.K[0, 0]
        gy, gx = np.mgrid[0:v.height, 0:v.width].astype(np.float32)
        pts = np.stack([gx.ravel(), gy.ravel()], 1)[:, None, :]
        und = cv2.undistortPoints(pts, Kcv, np.array([k1, 0, 0, 0.0]), P=Kcv).reshape(v.height, v.width, 2)
        img = cv2.imread(str(syn.image_path(v.name)))
        warped = cv2.remap(img, und[..., 0], und[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        cv2.imwrite(str(scene / "images" / v.name), warped)
        views.append(KnownView(v.name, v.width, v.height, v.K, v.cam_from_world, camera_model="SIMPLE_RADIAL",
                               camera_params=np.array([f, v.K[0, 2], v.K[1, 2], k1])))
    write_known_model(scene, views)
    res = run_sfm(scene, SfmOptions(), log=lambda s: None)
    assert res.summary["undistorted"]
    rec = res.reconstruction
    assert all(c.model.name in ("PINHOLE", "SIMPLE_PINHOLE") for c in rec.cameras.values())
    assert res.image_dir == res.work_dir / "sfm" / "undistorted" / "images"
    im0 = cv2.imread(str(res.image_dir / views[0].name))
    cam0 = rec.cameras[next(iter(rec.images.values())).camera_id]
    assert im0.shape[1::-1] == (cam0.width, cam0.height)
    zs, gts = [], []
    for v in views:
        z, g = _gt_depth_at_points(syn, v.name, rec)
        zs.append(z[g > 0]), gts.append(g[g > 0])
    z, g = np.concatenate(zs), np.concatenate(gts)
    assert len(z) > 200 and np.median(np.abs(z - g) / g) < 0.01
    # the stored per-view points are in the undistorted (pinhole) images
    vp = load_view_points(sparse_path(res.work_dir, views[0].name))
    assert (vp.width, vp.height) == (cam0.width, cam0.height) and len(vp) > 50


def test_spatial_matching_uses_known_positions(tmp_path):
    syn = generate_scene(tmp_path / "s", SyntheticSceneConfig(seed=3, kind="object", num_views=8,
                                                              write_known_cameras=True))
    res = run_sfm(syn.root, SfmOptions(matcher="spatial", spatial_max_neighbors=3), log=lambda s: None)
    import pycolmap
    db = pycolmap.Database.open(str(res.work_dir / "sfm" / "database.db"))
    n_pairs = db.num_matched_image_pairs()
    db.close()
    assert n_pairs <= 8 * 3 < 8 * 7 / 2 + 4  # fewer pairs than exhaustive (28)
    assert res.reconstruction.num_reg_images() == 8 and res.reconstruction.num_points3D() > 200
    # without known positions the spatial matcher is refused clearly
    syn2 = generate_scene(tmp_path / "u", SyntheticSceneConfig(seed=3, kind="object", num_views=4))
    with pytest.raises(SfmError, match="spatial"):
        run_sfm(syn2.root, SfmOptions(matcher="spatial"), log=lambda s: None)


def test_changed_image_invalidates_features(tmp_path):
    syn = generate_scene(tmp_path / "s", SyntheticSceneConfig(seed=4, kind="object", num_views=4, arc_deg=90,
                                                              write_known_cameras=True))
    opts = SfmOptions(affine_shape=False)  # plain SIFT: the test is about the cache, not the features
    run_sfm(syn.root, opts, log=lambda s: None)
    p = syn.image_path(syn.views[0].name)
    img = cv2.imread(str(p))
    cv2.imwrite(str(p), np.ascontiguousarray(img[:, ::-1]))
    again = run_sfm(syn.root, opts, log=lambda s: None)
    assert not again.summary["stages"]["features"].get("cached")
    third = run_sfm(syn.root, opts, log=lambda s: None)
    assert all(v.get("cached") for v in third.summary["stages"].values())


def test_bench_sfm_judges_defaults_against_the_best_value_per_scene(tmp_path):
    """murre.reconstruct.bench_sfm: a default passes when it is within 1 % of the best F (relative) on a scene with a
    reference mesh, else within 2 % of the best AbsRel, knob by knob (``ok_both``: within both); grid sweeps are in
    cells along the longest side, the automatic step as 0."""
    from murre.reconstruct.bench_sfm import BenchScene, Run, choice_rows, grid_steps

    sc = BenchScene("s", tmp_path, mesh=tmp_path / "m.ply", thresholds=[0.05])

    def run(value, f, absrel, knob="min_triangulation_angle"):
        return Run("s", "sift", knob, value, {}, {"F@0.05": f, "absrel": absrel})

    defaults = {"min_triangulation_angle": 5.0, "two_view_tracks": True}
    # F 0.5 % below the best, AbsRel 1 % above: within both bounds
    rows = choice_rows(sc, [run(1.5, 0.400, 0.101), run(5.0, 0.398, 0.102)], defaults)
    assert len(rows) == 1 and rows[0]["ok"] and rows[0]["f_best"] == 1.5 and rows[0]["e_best"] == 1.5
    assert rows[0]["f_loss"] == pytest.approx(0.005) and rows[0]["e_loss"] == pytest.approx(0.102 / 0.101 - 1)
    # 1.5 % of F lost: out of bounds, although the AbsRel is the best
    r = choice_rows(sc, [run(1.5, 0.400, 0.12), run(5.0, 0.394, 0.10)], defaults)[0]
    assert not r["ok"] and not r["ok_both"]
    # 3 % more AbsRel with the best F: within the scene's primary bound (F, it has a mesh), not within both
    r = choice_rows(sc, [run(1.5, 0.39, 0.100), run(5.0, 0.40, 0.103)], defaults)[0]
    assert r["ok"] and not r["ok_both"]
    # without a mesh the depth error is the criterion
    nomesh = BenchScene("n", tmp_path)
    nrun = [Run("n", "sift", "min_triangulation_angle", v, {}, {"absrel": e}) for v, e in ((1.5, 0.100), (5.0, 0.103))]
    assert not choice_rows(nomesh, nrun, defaults)[0]["ok"]
    # a failed run is the worst of every figure: a failing default is out of bounds, a failing other value is not best
    failed = Run("s", "sift", "min_triangulation_angle", 1.5, {}, {"error": "TSDF fusion: no valid depth in any view"})
    r = choice_rows(sc, [failed, run(5.0, 0.30, 0.2)], defaults)[0]
    assert r["ok"] and r["f_best"] == 5.0 and r["e_best"] == 5.0 and r["failed"] == [1.5]
    r = choice_rows(sc, [run(1.5, 0.30, 0.2), Run("s", "sift", "min_triangulation_angle", 5.0, {}, failed.metrics)],
                    defaults)[0]
    assert not r["ok"] and not r["ok_both"] and r["f_loss"] == 1.0
    # knobs are judged separately; a knob whose default was not measured is not judged
    rows = choice_rows(sc, [run(5.0, 0.4, 0.1), run(True, 0.4, 0.1, "two_view_tracks"),
                            run(False, 0.3, 0.2, "two_view_tracks")], defaults)
    assert [r["knob"] for r in rows] == ["min_triangulation_angle", "two_view_tracks"] and all(r["ok"] for r in rows)
    assert choice_rows(sc, [run(1.5, 0.4, 0.1)], defaults) == []
    assert grid_steps(640) == [0, 8, 5, 4] and grid_steps(384) == [0, 5, 3, 2] and grid_steps(1600) == [0, 20, 13, 10]
def test_bench_sfm_heldout_absrel_against_numpy():
    """The temple's and DTU's figure: the KNN densification (k=3, weights 1/distance between pixel centres) of a
    view's points without those within 2 px of a held-out reference point, read at that point; the expectation
    is brute-force numpy."""
    from murre.depth.sparse import ViewPoints
    from murre.reconstruct.bench_sfm import heldout_absrel

    rng = np.random.default_rng(0)
    W, H = 64, 48
    cols, rows = rng.integers(0, W, 14), rng.integers(0, H, 14)
    cols[0], rows[0] = 31, 21  # within 2 px of the held-out point: left out
    keep = ~((np.abs(cols - 30) <= 2) & (np.abs(rows - 20) <= 2))
    z = rng.uniform(2.0, 3.0, 14)
    vp = ViewPoints("a", W, H, cols + 0.5, rows + 0.5, z, np.zeros(14), np.full(14, 2))
    ref = {"a": (np.array([30.5]), np.array([20.5]), np.array([2.5]))}
    d = np.hypot(cols[keep] - 30, rows[keep] - 20)
    nn = np.argsort(d)[:3]
    pred = np.sum(z[keep][nn] / d[nn]) / np.sum(1 / d[nn])
    a, n = heldout_absrel({"a": vp}, ref, folds=1)
    assert n == 1 and a == pytest.approx(abs(pred - 2.5) / 2.5, rel=1e-4)
    # two folds over two reference points: each is predicted without the other's neighbours
    ref2 = {"a": (np.array([30.5, 5.5]), np.array([20.5, 40.5]), np.array([2.5, 2.2]))}
    a2, n2 = heldout_absrel({"a": vp}, ref2, folds=2)
    assert n2 == 2 and np.isfinite(a2)


def _flags(res) -> dict:
    return {k: bool(v.get("cached")) for k, v in res.summary["stages"].items()}


def test_edited_sfm_outputs_are_recomputed(tmp_path):
    """An edited WORK/sparse/<view>.npz was trusted ("cached", and depth used the edited points), and a
    truncated sfm/model/points3D.bin stopped the run (exit 2): both are recorded like every stage output and
    recomputed; load_sfm (predict_depth.py, fuse.py) refuses a changed result in one line."""
    from murre.scene import read_model
    from murre.sfm import load_sfm

    syn = generate_scene(tmp_path / "s", SyntheticSceneConfig(seed=4, kind="object", num_views=4, arc_deg=90,
                                                              write_known_cameras=True))
    opts = SfmOptions(affine_shape=False)
    res = run_sfm(syn.root, opts, log=lambda s: None)
    work = res.work_dir
    sp = sparse_path(work, syn.views[0].name)
    good = load_view_points(sp)
    d = dict(np.load(sp))
    d["z"] = d["z"] * 3
    np.savez(sp, **d)
    logs = []
    again = run_sfm(syn.root, opts, log=logs.append)
    assert _flags(again) == {"features": True, "matching": True, "reconstruction": True, "undistortion": True,
                             "sparse": False}
    assert any(line.startswith("[sfm] sparse: recomputing: ") and str(sp) in line and "not the file this stage wrote"
               in line for line in logs), logs
    np.testing.assert_array_equal(load_view_points(sp).z, good.z)
    assert again.fingerprint != res.fingerprint  # what the depth stage keys on: its views are recomputed

    sp.write_bytes(sp.read_bytes()[:200])
    with pytest.raises(SfmError, match=rf"{sp} is not the file this stage wrote"):
        load_sfm(work)
    with pytest.raises(SceneError, match=rf"^{sp}: cannot read the view's sparse points"):
        load_view_points(sp)
    pts = work / "sfm" / "model" / "points3D.bin"
    n_points = read_model(pts.parent).num_points3D()
    pts.write_bytes(pts.read_bytes()[: pts.stat().st_size // 2])
    third = run_sfm(syn.root, opts, log=logs.append)
    assert _flags(third) == {"features": True, "matching": True, "reconstruction": True, "undistortion": False,
                             "sparse": False}
    assert read_model(pts.parent).num_points3D() == n_points
    np.testing.assert_array_equal(load_view_points(sp).z, good.z)
    assert all(_flags(run_sfm(syn.root, opts, log=lambda s: None)).values())


def test_records_of_an_earlier_version_are_kept(tmp_path):
    """A state.json written before the stage engine (records without outputs) is reused as it is, with the
    same SfM fingerprint (so finished depth stays valid), and its outputs are recorded from then on."""
    import json

    from murre.sfm import load_sfm

    syn = generate_scene(tmp_path / "s", SyntheticSceneConfig(seed=4, kind="object", num_views=3, arc_deg=60,
                                                              write_known_cameras=True))
    opts = SfmOptions(affine_shape=False)
    res = run_sfm(syn.root, opts, log=lambda s: None)
    state = res.work_dir / "sfm" / "state.json"
    doc = json.loads(state.read_text())
    doc["stages"] = {k: {f: v[f] for f in ("fingerprint", "seconds", "stats") if f in v}
                     for k, v in doc["stages"].items()}  # the format of the previous version
    state.write_text(json.dumps(doc))
    again = run_sfm(syn.root, opts, log=lambda s: None)
    assert all(_flags(again).values()) and again.fingerprint == res.fingerprint == load_sfm(res.work_dir).fingerprint
    assert all("outputs" in v for v in json.loads(state.read_text())["stages"].values())


def test_space_estimate_bounds_the_database(synthetic_known):
    """The free-space check's estimate of the features stage covers the database COLMAP wrote on a synthetic
    scene (textured everywhere: SIFT's densest case) at its measured peak with the write-ahead log, 3.2x the
    final file (docs/measurements/sfm_disk.md)."""
    import json

    from murre.sfm.features import resolve_sift_settings
    from murre.sfm.pipeline import sfm_space_needs

    syn, res = synthetic_known
    images = json.loads((res.work_dir / "sfm" / "state.json").read_text())["images"]
    opts = SfmOptions()
    num_features, _, _ = resolve_sift_settings(opts.max_num_features, opts.affine_shape, opts.max_ratio, len(images),
                                               True)
    need = sfm_space_needs(images, opts, "exhaustive", False, num_features)
    assert need["features"] >= 3.2 * (res.work_dir / "sfm" / "database.db").stat().st_size
