"""Benchmark harness: reconstruct (run=true) and/or score a benchmark, print the paper-format table.

    python scripts/evaluate.py benchmark=dtu data_root=/data/DTU gt_root=/data/Offical_DTU_Dataset
    python scripts/evaluate.py benchmark=replica data_root=/data/Replica run=true
    python scripts/evaluate.py benchmark=waymo data_root=/data/waymo/processed/training pred=/preds/{scene}
    python scripts/evaluate.py ablation=speed benchmark=replica data_root=/data/Replica run=true   # multirun
    python scripts/evaluate.py collect=multirun/eval_replica_speed/DATE   # re-print a sweep's table

See docs/evaluation.md for the data layouts and every option (configs/evaluate.yaml; the benchmarks' protocols: murre/benchmarks/config.py).
"""
from __future__ import annotations

import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

from murre.benchmarks.config import PATH_KEYS, register_configs
from murre.core.schema import verbatim_overrides

register_configs()  # the schema nodes (evaluate_schema, benchmark/<name>) before Hydra composes evaluate.yaml


@hydra.main(version_base="1.3", config_path="../configs", config_name="evaluate")
def main(cfg: DictConfig) -> None:
    from omegaconf import OmegaConf

    from murre.evaluation.common import EvaluationError

    if not cfg.get("collect") and (OmegaConf.is_missing(cfg, "data_root") or not cfg.data_root):
        print(f"error: data_root is not set: pass data_root=DIR, the {cfg.benchmark.name} dataset folder "
              f"(layouts: docs/evaluation.md)", file=sys.stderr)
        raise SystemExit(2)
    if not cfg.get("collect") and not Path(str(cfg.data_root)).is_dir():
        print(f"error: {cfg.data_root}: data_root does not exist (the {cfg.benchmark.name} dataset folder)",
              file=sys.stderr)
        raise SystemExit(2)
    try:
        if cfg.get("collect"):
            from murre.benchmarks.hydra_callbacks import write_sweep_table

            name = cfg.ablation.name if cfg.get("ablation") else "ablation"
            if write_sweep_table(cfg.collect, name) is None:
                raise SystemExit(1)
            return
        from murre.benchmarks.harness import evaluate

        evaluate(cfg)
    except EvaluationError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    from murre.core.cli import run_main

    sys.argv = [sys.argv[0]] + verbatim_overrides(sys.argv[1:], PATH_KEYS)  # paths are data, never interpolated
    run_main(main, "finished scenes are kept; rerun to resume")
