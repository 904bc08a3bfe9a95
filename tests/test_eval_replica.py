"""Replica pipeline on a fixture in the MonoSDF layout (cameras.npz, traj.txt, cull_GTmesh/<name>.ply)."""
from pathlib import Path

import numpy as np
import pytest

from murre.benchmarks.harness import evaluate
from murre.evaluation import Geometry, save_geometry
from tests.helpers.benchmarks import box_room, grid_plane, write_replica_fixture

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def compose(overrides):
    from hydra import compose as _compose
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return _compose("evaluate", overrides=overrides)


@pytest.fixture(scope="module")
def replica(tmp_path_factory):
    root = tmp_path_factory.mktemp("replica")
    info = write_replica_fixture(root / "Replica", scan="scan2", gt_name="room1", write_images=False)
    write_replica_fixture(root / "Replica", scan="scan4", gt_name="office0", write_images=False)
    lo, hi = np.array(info["lo"]), np.array(info["hi"])
    floater = grid_plane(6, 7, 0, 1, 0.25, z=1.0)  # outside the GT box: cropped away
    for scene, d in (("room_1", 0.02), ("office_0", 0.1)):
        room = box_room(lo + d, hi - d, 0.1)
        g = Geometry(np.concatenate([room.vertices, floater.vertices]),
                     np.concatenate([room.faces, floater.faces + len(room.vertices)]))
        save_geometry(root / "recons" / scene / "mesh.ply", g)
        save_geometry(root / "normalised" / scene / "mesh.ply", g.transformed(np.linalg.inv(info["scale_mat"])))
    return root


def test_replica_harness_fscore_around_threshold(replica, tmp_path):
    cfg = compose(["benchmark=replica", f"data_root={replica}/Replica", f"pred_root={replica}/recons",
                   f"out_dir={tmp_path}", "scenes=[room_1,office_0]", "scene_root=unused"])
    r = evaluate(cfg, verbose=False)
    m = {s["scene"]: s["metrics"] for s in r["scenes"]}
    # walls 2 cm inside the GT room: every distance < 5 cm -> F = 1; 10 cm inside -> F = 0
    assert m["room_1"]["fscore"] == 1.0 and m["room_1"]["accuracy"] == pytest.approx(0.02, abs=0.004)
    assert m["office_0"]["fscore"] == 0.0 and m["office_0"]["chamfer"] == pytest.approx(0.1, abs=0.005)
    assert m["room_1"]["num_pred"] == m["room_1"]["num_gt"] == 200_000
    assert r["scenes"][0]["paper"]["Murre"] == 0.84 and r["scenes"][1]["paper"]["Murre"] == 0.90
    assert r["average"]["paper"]["MonoSDF"] is None  # the paper gives MonoSDF's average only
    assert (tmp_path / "replica.md").is_file() and (tmp_path / "replica_bars.png").is_file()
    r_n = evaluate(compose(["benchmark=replica", f"data_root={replica}/Replica", f"pred_root={replica}/normalised",
                            f"out_dir={tmp_path}/n", "scenes=[room_1]", "scene_root=unused", "plots=false",
                            "benchmark.protocol.mesh_space=normalized"]), verbose=False)
    assert r_n["scenes"][0]["metrics"]["fscore"] == 1.0
    assert r_n["scenes"][0]["metrics"]["accuracy"] == pytest.approx(m["room_1"]["accuracy"], rel=1e-6)


def test_open_choices_record_the_scenes_that_ran(replica, tmp_path):
    """``scenes=[room_1]`` limits the run: the open-choices note records that scene, not the config's three."""
    from murre.benchmarks.harness import merge_results

    full = compose(["benchmark=replica", "data_root=/d"]).benchmark.scenes
    assert list(full) == ["room_1", "office_0", "office_2"]
    runs = {}
    for scene in ("room_1", "office_0"):
        runs[scene] = evaluate(compose(["benchmark=replica", f"data_root={replica}/Replica",
                                        f"pred_root={replica}/recons", f"out_dir={tmp_path}/{scene}",
                                        f"scenes=[{scene}]", "scene_root=unused", "plots=false",
                                        "benchmark.protocol.n_samples=5000"]), verbose=False)
        oc = runs[scene]["open_choices"]["benchmark.scenes"]
        assert oc["value"] == [scene] and oc["config_value"] == list(full)
        text = (tmp_path / scene / "replica.md").read_text()
        assert f'`benchmark.scenes` = `["{scene}"]` (the scenes this run was limited to' in text
    merged = merge_results(list(runs.values()))["open_choices"]["benchmark.scenes"]
    assert merged["value"] == ["room_1", "office_0"] and merged["config_value"] == list(full)
    from murre.benchmarks.harness import open_choices, scene_specs, to_plain

    cfg = to_plain(compose(["benchmark=replica", "data_root=/d", "scene_root=s", "out_dir=o"]))  # not limited: the config's list, as it is
    assert open_choices(cfg, [s.key for s in scene_specs(cfg)])["benchmark.scenes"] == {"value": list(full),
                                                                                       "note": merged["note"]}
