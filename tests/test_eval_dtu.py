"""DTU pipeline on a fixture written in the MonoSDF/IDR layout + the official GT format (.mat, STL PLY)."""
import csv
import json
from pathlib import Path

import numpy as np
import pytest

from murre.benchmarks.harness import evaluate
from murre.evaluation import EvaluationError, Geometry, save_geometry
from tests.helpers.benchmarks import grid_plane, write_dtu_fixture

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def compose(overrides):
    from hydra import compose as _compose
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return _compose("evaluate", overrides=overrides)


@pytest.fixture(scope="module")
def dtu(tmp_path_factory):
    root = tmp_path_factory.mktemp("dtu")
    info = write_dtu_fixture(root / "DTU", scan=24, write_images=False)
    write_dtu_fixture(root / "DTU", scan=37, write_images=False)
    # the NeuS layout: cameras_sphere.npz instead of cameras.npz
    (root / "DTU" / "scan37" / "cameras.npz").rename(root / "DTU" / "scan37" / "cameras_sphere.npz")
    S_inv = np.linalg.inv(info["scale_mat"])
    for scan, d in ((24, 1.0), (37, 2.0)):  # murre reconstructions in the normalised frame
        g = grid_plane(-10, 10, -10, 10, 0.5, z=d).transformed(S_inv)
        save_geometry(root / "preds" / f"scan{scan}" / "murre" / "points.ply", Geometry(g.vertices, None))
    # a world-frame (mm) mesh with a floater outside every mask, for the culling test
    plane = grid_plane(-10, 10, -10, 10, 0.5, z=1.0)
    fl = grid_plane(16, 18, -1, 1, 0.5, z=0.0)
    save_geometry(root / "world" / "scan24.ply", Geometry(np.concatenate([plane.vertices, fl.vertices]),
                                                         np.concatenate([plane.faces, fl.faces + len(plane.vertices)])))
    return root


def _base(root, out, *extra):
    return [f"data_root={root}/DTU", f"scene_root={root}/preds", f"out_dir={out}", *extra]


def test_dtu_harness_points_normalised(dtu, tmp_path):
    cfg = compose(["benchmark=dtu", *_base(dtu, tmp_path / "a"), "scenes=[scan24,scan37]"])
    r = evaluate(cfg, verbose=False)
    ch = {s["scene"]: s["metrics"]["chamfer"] for s in r["scenes"]}
    assert ch["scan24"] == pytest.approx(1.0, abs=0.03) and ch["scan37"] == pytest.approx(2.0, abs=0.03)
    assert r["average"]["metrics"]["chamfer"] == pytest.approx((ch["scan24"] + ch["scan37"]) / 2)
    assert r["scenes"][0]["paper"] == {"Murre": 1.31, "MonoSDF": 3.47}  # tab:dtu-all, scan24
    assert r["average"]["paper"]["Murre"] == pytest.approx((1.31 + 3.14) / 2)
    assert r["open_choices"]["benchmark.geometry"]["value"] == "points"
    out = tmp_path / "a"
    for f in ("dtu.csv", "dtu.md", "dtu_bars.png", "results.json"):
        assert (out / f).is_file() and (out / f).stat().st_size > 0
    rows = list(csv.reader((out / "dtu.csv").open()))
    assert rows[0][0] == "Scene" and [r_[0] for r_ in rows[1:]] == ["scan24", "scan37", "Average"]
    md = (out / "dtu.md").read_text()
    assert "Open protocol choices" in md and "benchmark.protocol.mesh_space" in md
    # seeded: a second run gives identical numbers
    r2 = evaluate(cfg, out_dir=tmp_path / "b", verbose=False)
    assert [s["metrics"] for s in r2["scenes"]] == [s["metrics"] for s in r["scenes"]]


def test_dtu_harness_world_mesh_is_culled(dtu, tmp_path):
    over = ["benchmark=dtu", *_base(dtu, tmp_path), "scenes=[scan24]", f"pred='{dtu}/world/{{scene}}.ply'",
            "benchmark.protocol.mesh_space=world", "plots=false"]
    culled = evaluate(compose(over), verbose=False)["scenes"][0]["metrics"]
    raw = evaluate(compose(over + ["benchmark.protocol.cull=false"]), verbose=False)["scenes"][0]["metrics"]
    assert culled["geometry"] == "mesh"
    assert culled["num_culled_vertices"] < culled["num_input_vertices"]
    assert culled["chamfer"] == pytest.approx(1.0, abs=0.02)
    assert raw["accuracy"] > culled["accuracy"] + 0.03  # the floater counts without culling


def test_dtu_missing_reconstruction(dtu, tmp_path):
    over = ["benchmark=dtu", *_base(dtu, tmp_path), "scenes=[scan24,scan40]", "plots=false"]
    with pytest.raises(EvaluationError, match="scan40"):
        evaluate(compose(over), verbose=False)
    r = evaluate(compose(over + ["missing=skip"]), verbose=False)
    assert [s["status"] for s in r["scenes"]] == ["ok", "missing"]
    assert r["average"]["num_scenes"] == 1
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["scenes"][1]["status"] == "missing"
