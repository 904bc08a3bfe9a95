"""Waymo pipeline on a fixture in the NOTR layout: LiDAR -> z-depth at the prediction's resolution, RMSE."""
import json
from pathlib import Path

import numpy as np
import pytest

from murre.benchmarks.harness import evaluate
from tests.helpers.benchmarks import write_waymo_fixture

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def compose(overrides):
    from hydra import compose as _compose
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return _compose("evaluate", overrides=overrides)


def write_predictions(info, pred_dir: Path, offset: float, scale_down: int = 2, far: bool = False):
    W, H = info["size"]
    for t in range(info["n_steps"]):
        for c in info["cameras"]:
            z = info["depth"](t, c, (W // scale_down, H // scale_down)) + offset
            if far:
                z[:] = 500.0  # clipped to 80 m
            f = pred_dir / "depth" / f"{t:03d}_{c}.jpg.npy"
            f.parent.mkdir(parents=True, exist_ok=True)
            np.save(f, z.astype(np.float32))
            (pred_dir / "depth" / f"{t:03d}_{c}.jpg.json").write_text(json.dumps({"timings": {"total": 0.5}}))


def test_waymo_harness_rmse(tmp_path):
    infos = {idx: write_waymo_fixture(tmp_path / "waymo", index=idx, cameras=(0, 1, 2), write_images=True)
             for idx in ("003", "019")}
    write_predictions(infos["003"], tmp_path / "rec" / "003" / "murre", offset=1.0)
    write_predictions(infos["019"], tmp_path / "rec" / "019" / "murre", offset=0.0, far=True)
    cfg = compose(["benchmark=waymo", f"data_root={tmp_path}/waymo", f"scene_root={tmp_path}/rec",
                   f"out_dir={tmp_path}/out", "scenes=[3,19]"])
    r = evaluate(cfg, verbose=False)
    s = {x["scene"]: x for x in r["scenes"]}
    assert s["003"]["label"] == "seg1006130" and s["003"]["paper"]["Murre"] == 2.11
    fr = s["003"]["metrics"]["frame_rmse"]
    assert fr["000_0.jpg"] == pytest.approx(1.0, abs=1e-5) and fr["001_0.jpg"] == pytest.approx(1.0, abs=1e-5)
    assert s["003"]["metrics"]["rmse"] == pytest.approx(1.0, abs=0.15)  # yawed cameras: sub-pixel depth spread
    assert s["003"]["metrics"]["num_frames"] == 6
    assert s["003"]["metrics"]["delta1"] == 1.0 and 0.03 < s["003"]["metrics"]["abs_rel"] < 0.08  # 1 m at 15-20 m
    # prediction 500 m everywhere, clipped to 80: wall z = 18.5 / 17.5 m for the front camera
    assert s["019"]["metrics"]["frame_rmse"]["000_0.jpg"] == pytest.approx(80 - 18.5, abs=1e-4)
    assert r["average"]["metrics"]["rmse"] == pytest.approx(np.mean([s["003"]["metrics"]["rmse"], s["019"]["metrics"]["rmse"]]))
    assert r["timing"]["seconds_per_view"] == pytest.approx(0.5)
    for f in ("waymo.csv", "waymo.md", "waymo_bars.png", "waymo_errors.png"):
        assert (tmp_path / "out" / f).is_file()
    # TOP LiDAR only / front camera only / the StreetSurf frame range (seg1006130: frames [0, 163))
    r2 = evaluate(compose(["benchmark=waymo", f"data_root={tmp_path}/waymo", f"scene_root={tmp_path}/rec",
                           f"out_dir={tmp_path}/out2", "scenes=[3]", "plots=false", "benchmark.protocol.lasers=[0]",
                           "benchmark.protocol.cameras=[0]", "benchmark.protocol.frame_range=streetsurf"]), verbose=False)
    m2 = r2["scenes"][0]["metrics"]
    assert m2["num_frames"] == 2 and m2["rmse"] == pytest.approx(1.0, abs=1e-5)
    assert m2["mean_lidar_pixels"] < s["003"]["metrics"]["mean_lidar_pixels"]
