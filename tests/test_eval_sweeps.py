"""Sweeps over scenes with Hydra launchers: the basic launcher and submitit's local executor (the SLURM one's
twin) give the same merged benchmark table, equal to one run over the same scenes; the SLURM and local
launcher configs compose."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"


def _preds(tmp: Path) -> Path:
    """Two Waymo fixture scenes with predictions off by 1 m and 3 m (rmse 1 and 3)."""
    from tests.helpers.benchmarks import write_waymo_fixture

    for index, offset in (("003", 1.0), ("005", 3.0)):
        info = write_waymo_fixture(tmp / "waymo", index=index, cameras=(0,), n_steps=1, write_images=True)
        d = tmp / "scenes" / index / "murre" / "depth"
        d.mkdir(parents=True, exist_ok=True)
        np.save(d / "000_0.jpg.npy", info["depth"](0, 0) + offset)
        (d / "000_0.jpg.json").write_text(json.dumps({"timings": {"total": 2.0 * offset}}))
    return tmp


def _evaluate(tmp: Path, *extra: str):
    flags = [a for a in extra if a.startswith("-")]  # Hydra's -m comes before the overrides
    extra = tuple(a for a in extra if not a.startswith("-"))
    cmd = [sys.executable, str(REPO / "scripts" / "evaluate.py"), *flags, "benchmark=waymo", f"data_root={tmp}/waymo",
           f"scene_root={tmp}/scenes", "plots=false", "benchmark.protocol.cameras=[0]", *extra]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp, timeout=300)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    return p


def _rows(csv: Path) -> dict:
    lines = [ln.split(",") for ln in csv.read_text().splitlines()]
    return {r[0]: r[1:] for r in lines}


def test_scene_sweep_merged_alike_with_basic_and_submitit_local(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    tmp = _preds(tmp_path)
    _evaluate(tmp, "scenes=[3,5]", f"hydra.run.dir={tmp}/single")
    single = _rows(tmp / "single" / "waymo.csv")
    tables = {}
    for launcher in ("basic", "submitit_local"):
        sweep = tmp / f"sweep_{launcher}"
        _evaluate(tmp, "-m", "scenes=3,5", f"hydra.sweep.dir={sweep}", f"hydra/launcher={launcher}")
        jobs = sorted(p.parent.name for p in sweep.glob("*/results.json"))
        assert jobs == ["0", "1"]  # one scene per job
        for j in jobs:
            r = json.loads((sweep / j / "results.json").read_text())
            assert len(r["scenes"]) == 1
        merged = json.loads((sweep / "waymo_results.json").read_text())
        assert [s["scene"] for s in merged["scenes"]] == ["003", "005"]
        assert merged["average"]["metrics"]["rmse"] == pytest.approx(2.0, abs=1e-4)  # mean of 1 m and 3 m
        assert merged["timing"]["seconds_per_view"] == pytest.approx(4.0)
        tables[launcher] = _rows(sweep / "waymo.csv")
        assert (sweep / "waymo.md").is_file()
    # submitit ran each job through its own executor: its job folders hold the logs
    assert list((tmp / "sweep_submitit_local" / ".submitit").glob("*/*_log.out"))
    assert tables["basic"] == tables["submitit_local"] == single


@pytest.mark.parametrize("launcher,target", [("murre_slurm", "SlurmLauncher"), ("murre_local", "LocalLauncher"),
                                             ("submitit_slurm", "SlurmLauncher")])
def test_launcher_configs_compose(launcher, target):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        cfg = compose("evaluate", overrides=["benchmark=dtu", "data_root=/d", f"hydra/launcher={launcher}",
                                             "hydra.launcher.timeout_min=30"], return_hydra_config=True)
    lc = cfg.hydra.launcher
    assert lc._target_.endswith(target) and lc.timeout_min == 30
    if launcher == "murre_slurm":
        assert lc.gpus_per_node == 1 and lc.tasks_per_node == 1 and lc.name == "murre_dtu"
    assert cfg.hydra.callbacks.benchmark_table._target_ == "murre.benchmarks.hydra_callbacks.BenchmarkTable"


def test_merge_refuses_mixed_benchmarks_and_duplicate_scenes():
    from murre.benchmarks.harness import merge_results
    from murre.evaluation.common import EvaluationError

    row = {"scene": "003", "label": "003", "status": "ok", "metrics": {"rmse": 1.0}, "paper": {}}
    a = {"benchmark": "waymo", "metric": "rmse", "variant": None, "scenes": [row], "paper_columns": []}
    with pytest.raises(EvaluationError, match="more than one job"):
        merge_results([a, dict(a)])
    with pytest.raises(EvaluationError, match="cannot merge"):
        merge_results([a, {**a, "benchmark": "dtu"}])
