"""Every benchmark / ablation config composes; the ablation sweep (Hydra multirun) writes its table."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from murre.benchmarks.config import BENCHMARK_SCHEMAS
from murre.benchmarks.harness import BENCHMARKS, dotted, open_choices, recon_overrides, scene_specs, to_plain
from murre.benchmarks.paper import paper_ablations, paper_table, waymo_static32
from murre.reconstruct import load_config, options_from_config

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"
BENCH = sorted(BENCHMARK_SCHEMAS)  # each benchmark's protocol is its dataclass (benchmark/<name> in the ConfigStore)
ABL = sorted(p.stem for p in (CONFIGS / "ablation").glob("*.yaml"))


def compose(overrides, hydra_cfg=False):
    from hydra import compose as _compose
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return _compose("evaluate", overrides=overrides, return_hydra_config=hydra_cfg)


def _plain(cfg):
    from omegaconf import OmegaConf

    OmegaConf.update(cfg, "scene_root", "scenes")
    OmegaConf.update(cfg, "out_dir", "out")
    return to_plain(cfg)


EXPECTED = {"dtu": ("chamfer", 15), "replica": ("fscore", 3), "scannet": ("fscore", 4), "waymo": ("rmse", 32)}


def test_all_benchmarks_have_a_config():
    assert BENCH == sorted(BENCHMARKS) == sorted(EXPECTED)
    assert not (CONFIGS / "benchmark").exists(), "configs/benchmark/ restates the benchmarks' dataclasses"


@pytest.mark.parametrize("name", BENCH)
def test_benchmark_config_composes(name):
    cfg = _plain(compose([f"benchmark={name}", "data_root=/data"]))
    b = cfg["benchmark"]
    assert b["name"] == name and (b["metric"], len(b["scenes"])) == EXPECTED[name]
    paper = paper_table(name)
    specs = scene_specs(cfg)
    assert all(s.label in paper.cells for s in specs)  # every default scene has a row in the paper's table
    assert paper.average["Murre"] == {"dtu": 1.42, "replica": 0.85, "scannet": 0.700, "waymo": 2.83}[name]
    assert set(b["paper_columns"]) <= set(paper.methods) and b["paper_columns"][0] == "Murre"
    oc = open_choices(cfg)
    assert oc, "every benchmark records its open protocol choices"
    for key in oc:  # each names an existing config value
        node = cfg
        for part in key.split("."):
            assert part in node, key
            node = node[part]
    ckpt = cfg["recon"]["settings"]["model"]["checkpoint"]
    assert recon_overrides(cfg) == list(b["recon_overrides"]) + ([f"model.checkpoint={ckpt}"] if ckpt else [])
    # every override is valid for configs/reconstruct.yaml
    options_from_config(load_config(recon_overrides(cfg) + ["scene=/x"]))


def test_paper_numbers_averages_match_cells():
    for name in BENCH:
        t = paper_table(name)
        for m in t.methods:
            vals = [t.cells[r][m] for r in t.cells]
            if all(v is not None for v in vals) and t.average.get(m) is not None:
                assert np.mean(vals) == pytest.approx(t.average[m], abs=0.01), (name, m)
    assert len(waymo_static32()) == 32


@pytest.mark.parametrize("name", ABL)
def test_ablation_config_composes(name):
    cfg = compose([f"ablation={name}", "benchmark=replica", "data_root=/data"], hydra_cfg=True)
    from hydra.types import RunMode

    assert cfg.hydra.mode == RunMode.MULTIRUN
    swept = str(cfg.hydra.sweeper.params["ablation.variant"]).split(",")
    assert sorted(swept) == sorted(cfg.ablation.variants.keys())
    assert cfg.work_name == f"murre_{cfg.ablation.variant}"
    assert cfg.hydra.callbacks.ablation_table._target_ == "murre.benchmarks.hydra_callbacks.AblationTable"
    paper = {r["variant"] for r in paper_ablations() if r["table"] == cfg.ablation.table}
    assert paper and paper & set(swept)
    from omegaconf import OmegaConf

    for v in swept:  # every knob of every variant is one of recon.settings (reconstruct's own keys, no table)
        keys = dotted(OmegaConf.to_container(cfg.ablation.variants[v], resolve=False))
        assert set(keys) <= set(dotted(OmegaConf.to_container(cfg.recon.settings, resolve=False))), v
        ck = [f"ablation.checkpoints.{k}=/ckpt/{k}" for k in (cfg.ablation.get("checkpoints") or {})]
        c = compose([f"ablation={name}", "benchmark=replica", "data_root=/data", f"ablation.variant={v}", *ck])
        plain = _plain(c)
        assert list(plain["ablation"]["variants"]) == [v]  # only the selected variant is resolved
        over = recon_overrides(plain)
        options_from_config(load_config(over + ["scene=/x"]))  # valid keys / values of configs/reconstruct.yaml
        for key, value in dotted(plain["ablation"]["variants"][v]).items():
            assert f"{key}={str(value).lower() if isinstance(value, bool) else value}" in over, (key, over)
    # unset checkpoints fail loudly, only when a reconstruction would use them
    plain = _plain(compose([f"ablation={name}", "benchmark=replica", "data_root=/data"]))
    if any(v == "???" for v in plain["ablation"]["variants"][plain["ablation"]["variant"]].values()):
        with pytest.raises(Exception, match="not set"):
            recon_overrides(plain)


def _waymo_preds(tmp, variant, offset, seconds):
    from tests.helpers.benchmarks import write_waymo_fixture

    info = write_waymo_fixture(tmp / "waymo", index="003", cameras=(0,), n_steps=1, write_images=True)
    d = tmp / "scenes" / "003" / f"murre_{variant}" / "depth"
    d.mkdir(parents=True, exist_ok=True)
    np.save(d / "000_0.jpg.npy", info["depth"](0, 0) + offset)
    (d / "000_0.jpg.json").write_text(json.dumps({"timings": {"total": seconds}}))


def test_ablation_multirun_writes_the_table(tmp_path):
    _waymo_preds(tmp_path, "s10_e5_ransac", 1.0, 12.0)
    _waymo_preds(tmp_path, "s1_e1_none", 2.0, 0.5)
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, str(REPO / "scripts" / "evaluate.py"), "ablation=speed", "benchmark=waymo",
           f"data_root={tmp_path}/waymo", f"scene_root={tmp_path}/scenes", "scenes=[3]", "plots=false",
           "benchmark.protocol.cameras=[0]", "ablation.variant=s10_e5_ransac,s1_e1_none", f"hydra.sweep.dir={sweep}"]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert p.returncode == 0, p.stderr[-3000:]
    md = (sweep / "speed.md").read_text()
    assert "s10_e5_ransac" in md and "12.166" in md and "0.829" in md  # paper rows of tab:ablation-speed
    rows = [ln.split(",") for ln in (sweep / "speed.csv").read_text().splitlines()]
    by = {r[0]: r for r in rows[1:]}
    hdr = rows[0]
    assert float(by["s10_e5_ransac"][hdr.index("time (s / view)")]) == pytest.approx(12.0)
    assert float(by["s1_e1_none"][hdr.index("rmse (m)")]) == pytest.approx(2.0, abs=1e-4)
    assert (sweep / "speed.png").is_file()
    # collect= re-prints an existing sweep
    p2 = subprocess.run([sys.executable, str(REPO / "scripts" / "evaluate.py"), f"collect={sweep}", "ablation=speed",
                         "hydra.mode=RUN", f"hydra.run.dir={tmp_path}/c"], capture_output=True, text=True, timeout=120)
    assert p2.returncode == 0, p2.stderr[-3000:]
    assert "s1_e1_none" in p2.stdout
