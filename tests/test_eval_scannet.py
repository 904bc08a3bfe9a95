"""ScanNet pipeline on fixtures in the Manhattan-SDF and MonoSDF layouts (re-fusion, world transform, F@5cm)."""
from pathlib import Path

import numpy as np
import pytest

from murre.benchmarks.harness import evaluate
from murre.evaluation import save_geometry
from tests.helpers.benchmarks import box_room, write_scannet_fixture

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def compose(overrides):
    from hydra import compose as _compose
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return _compose("evaluate", overrides=overrides)


def test_scannet_manhattan_harness(tmp_path):
    info = write_scannet_fixture(tmp_path / "scannet", scene="0050_00", write_images=False)
    write_scannet_fixture(tmp_path / "scannet", scene="0084_00", write_images=False)
    lo, hi = np.array(info["lo"]), np.array(info["hi"])
    for scene, d in (("0050_00", 0.0), ("0084_00", 0.1)):  # normalised frame, as the dataset's poses
        save_geometry(tmp_path / "rec" / scene / "mesh.ply", box_room(lo + d, hi - d, 0.05).transformed(info["to_normalized"]))
    cfg = compose(["benchmark=scannet", f"data_root={tmp_path}/scannet", f"pred_root={tmp_path}/rec",
                   f"out_dir={tmp_path}/out", "scenes=[0050_00,0084_00]", "scene_root=unused"])
    r = evaluate(cfg, verbose=False)
    m = {s["scene"]: s["metrics"] for s in r["scenes"]}
    assert m["0050_00"]["fscore"] > 0.97 and m["0050_00"]["precision"] == 1.0
    assert m["0084_00"]["fscore"] == 0.0 and m["0084_00"]["accuracy"] == pytest.approx(0.1, abs=0.01)
    assert m["0050_00"]["num_frames"] == 38 and m["0050_00"]["preset"] == "manhattan"
    assert r["scenes"][0]["paper"]["Murre"] == 0.750
    assert r["open_choices"]["benchmark.protocol.refuse"]["value"] is True
    # without re-fusion the prediction's own vertices are scored (here: the GT's vertices)
    r2 = evaluate(compose(["benchmark=scannet", f"data_root={tmp_path}/scannet", f"pred_root={tmp_path}/rec",
                           f"out_dir={tmp_path}/out2", "scenes=[0050_00]", "scene_root=unused", "plots=false",
                           "benchmark.protocol.refuse=false"]), verbose=False)
    assert r2["scenes"][0]["metrics"]["fscore"] == 1.0


def test_scannet_monosdf_preset(tmp_path):
    info = write_scannet_fixture(tmp_path / "scannet", scene="0050_00", preset="monosdf", write_images=False)
    rec = box_room(info["lo"], info["hi"], 0.1).transformed(np.linalg.inv(info["scale_mat"]))
    save_geometry(tmp_path / "rec" / "0050_00" / "mesh.ply", rec)
    cfg = compose(["benchmark=scannet", f"data_root={tmp_path}/scannet", f"pred_root={tmp_path}/rec",
                   f"out_dir={tmp_path}/out", "scenes=[0050_00]", "scene_root=unused", "plots=false",
                   "benchmark.protocol.preset=monosdf", "benchmark.protocol.voxel=0.02",
                   f"benchmark.protocol.monosdf_size=[{info['size'][0]},{info['size'][1]}]"])
    m = evaluate(cfg, verbose=False)["scenes"][0]["metrics"]
    assert m["preset"] == "monosdf" and m["num_frames"] == 38  # every 10th pose file, the -inf ones dropped
    assert m["fscore"] > 0.97
