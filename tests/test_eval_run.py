"""run=true: a murre scene folder per benchmark scene (images + known cameras), then the reconstruction."""
import json
from pathlib import Path

import numpy as np
import pytest

from murre.benchmarks.harness import prepare_scene, scene_specs, to_plain
from murre.scene import load_scene, project_points, read_model, views_from_reconstruction

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def compose(overrides):
    from hydra import compose as _compose
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return _compose("evaluate", overrides=overrides)


def _prepared(tmp_path, bench, data_root, scene, *extra):
    cfg = to_plain(compose([f"benchmark={bench}", f"data_root={data_root}", f"scene_root={tmp_path}/scenes",
                            f"out_dir={tmp_path}/out", f"scenes=[{scene}]", *extra]))
    spec = scene_specs(cfg)[0]
    d = prepare_scene(cfg, spec, tmp_path / "scenes" / spec.key)
    scene = load_scene(d)
    views = {v.name: v for v in views_from_reconstruction(read_model(scene.known_model_dir))}
    assert sorted(views) == scene.image_names and all((d / "images" / n).exists() for n in views)
    return cfg, views


def test_prepare_dtu_selects_the_views_in_the_normalised_frame(tmp_path):
    from tests.helpers.benchmarks import write_dtu_fixture

    info = write_dtu_fixture(tmp_path / "DTU", scan=24)
    _, views = _prepared(tmp_path, "dtu", tmp_path / "DTU", "scan24", "benchmark.protocol.views=[0,1,7]")
    assert sorted(views) == ["000000.png", "000001.png", "000007.png"]
    X = np.array([[3.0, -2.0, 0.0]])  # mm
    for i, name in ((0, "000000.png"), (7, "000007.png")):
        w2c = np.linalg.inv(info["c2w"][i])
        pc = X @ w2c[:3, :3].T + w2c[:3, 3]
        uv_ref = pc[:, :2] / pc[:, 2:] * info["K"][0, 0] + info["K"][:2, 2] + 0.5  # COLMAP half-pixel convention
        v = views[name]
        uv, _ = project_points(v.K, v.cam_from_world, X / 50.0)  # normalised frame = world / scale
        np.testing.assert_allclose(uv, uv_ref, atol=1e-6)


def test_prepare_replica_scannet_waymo_cameras(tmp_path):
    from murre.benchmarks.waymo import OPENCV_TO_WAYMO, load_lidar, project_lidar
    from tests.helpers.benchmarks import write_replica_fixture, write_scannet_fixture, write_waymo_fixture

    # Replica: MonoSDF 384x384 crops of the 1200x680 frames, world frame (metres)
    rinfo = write_replica_fixture(tmp_path / "Replica", scan="scan2", gt_name="room1")
    _, views = _prepared(tmp_path, "replica", tmp_path / "Replica", "room_1")
    X = np.array([[3.9, 1.2, 1.0]])
    T = np.linalg.inv(rinfo["poses"][0])
    pc = X @ T[:3, :3].T + T[:3, 3]
    uv_full = pc[:, :2] / pc[:, 2:] * 600 + [599.5, 339.5]
    uv_ref = (uv_full + 0.5 - [260, 0]) * 384 / 680  # crop 680x680, resize to 384 (COLMAP convention)
    v = views["000000_rgb.png"]
    np.testing.assert_allclose(project_points(v.K, v.cam_from_world, X)[0], uv_ref, atol=1e-6)
    assert len(views) == len(rinfo["poses"])

    # ScanNet (Manhattan-SDF): the dataset's normalised poses, intrinsic.txt
    sinfo = write_scannet_fixture(tmp_path / "scannet", scene="0050_00")
    _, views = _prepared(tmp_path, "scannet", tmp_path / "scannet", "0050_00")
    assert len(views) == 38 and "10.png" in views
    Xw = np.array([[2.0, 2.9, 1.0]])
    Xn = Xw @ sinfo["to_normalized"][:3, :3].T + sinfo["to_normalized"][:3, 3]
    T = np.linalg.inv(sinfo["poses"][1])
    pc = Xw @ T[:3, :3].T + T[:3, 3]
    uv_ref = pc[:, :2] / pc[:, 2:] * 40 + [39.5, 29.5] + 0.5
    v = views["10.png"]
    np.testing.assert_allclose(project_points(v.K, v.cam_from_world, Xn)[0], uv_ref, atol=1e-6)

    # Waymo (NOTR): cam_to_world = ego_pose @ cam_to_ego @ OpenCV->Waymo, re-based at the first ego pose
    winfo = write_waymo_fixture(tmp_path / "waymo", index="003", n_steps=2)
    _, views = _prepared(tmp_path, "waymo", tmp_path / "waymo", "3")
    assert sorted(views) == [f"{t:03d}_{c}.jpg" for t in range(2) for c in (0, 1, 2)]
    d = winfo["scene_dir"]
    pts = load_lidar(d / "lidar" / "001.bin")
    E0, E1 = (np.loadtxt(d / "ego_pose" / f"{t:03d}.txt") for t in (0, 1))
    Xw = pts @ (np.linalg.inv(E0) @ E1)[:3, :3].T + (np.linalg.inv(E0) @ E1)[:3, 3]
    v = views["001_1.jpg"]
    uv, z = project_points(v.K, v.cam_from_world, Xw)
    W, H = winfo["size"]
    ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    ref = project_lidar(pts, np.loadtxt(d / "extrinsics" / "1.txt") @ OPENCV_TO_WAYMO, winfo["K"], W, H, pixel="round")
    # COLMAP pixel (floor of the half-pixel coordinate) = the integer-centre coordinate rounded
    ui, vi = np.floor(uv[ok]).astype(int).T
    zz = np.full(H * W, np.inf)
    np.minimum.at(zz, vi * W + ui, z[ok])
    zz[~np.isfinite(zz)] = 0
    np.testing.assert_allclose(zz.reshape(H, W), ref, atol=1e-6)


def test_dtu_run_true_reconstructs_and_scores(tmp_path):
    """The whole loop on a 3-view fixture: prepare -> murre.reconstruct (SfM triangulation from the known
    cameras, baseline depth without a checkpoint, point fusion) -> DTU Chamfer (the fused points as they are,
    as the reference's pcd mode; then, re-scored, culled by the masks: a departure the output names)."""
    pytest.importorskip("murre.reconstruct")
    from murre.benchmarks.harness import evaluate
    from tests.helpers.benchmarks import write_dtu_fixture

    write_dtu_fixture(tmp_path / "DTU", scan=24, size=(320, 240), focal=800.0)
    base = ["benchmark=dtu", f"data_root={tmp_path}/DTU", "scenes=[scan24]", f"scene_root={tmp_path}/scenes",
            "benchmark.protocol.views=[0,1,7]", "recon.stream_output=false", "recon.settings.model.checkpoint=null",
            "recon.overrides=['report.enabled=false','progress=false']"]
    r = evaluate(compose(base + [f"out_dir={tmp_path}/out", "run=true"]), verbose=False)
    row = r["scenes"][0]
    assert row["status"] == "ok" and row["depth_source"] == "baseline"
    assert (tmp_path / "scenes" / "scan24" / "murre" / "points.ply").is_file()
    m = row["metrics"]
    assert m["num_in_obs"] > 1000 and m["culled"] is False and r["departures"] == []
    assert "fusion=dtu" in r["recon_overrides"] and "BASELINE DEPTH" in (tmp_path / "out" / "dtu.md").read_text()
    # the DTU default triangulates the known cameras with the dense matcher (issue 16)
    sfm = json.loads((tmp_path / "scenes" / "scan24" / "murre" / "sfm" / "summary.json").read_text())
    assert "sfm.matcher=dense" in r["recon_overrides"]
    assert sfm["matcher"] == "dense" and sfm["mode"] == "triangulation from known poses"
    # the same points culled by the masks: the textured background beside the 20 mm patch goes
    rc = evaluate(compose(base + [f"out_dir={tmp_path}/out_culled", "run=false", "benchmark.protocol.cull=true",
                                  "plots=false"]), verbose=False)
    mc = rc["scenes"][0]["metrics"]
    assert mc["culled"] is True and mc["num_culled_vertices"] < m["num_culled_vertices"]
    assert mc["chamfer"] < 1.5 and mc["chamfer"] < m["chamfer"]  # mm; a plane 300 mm away seen by 3 views
    assert "point cloud culled" in (tmp_path / "out_culled" / "dtu.md").read_text()
