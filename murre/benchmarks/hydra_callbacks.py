"""Hydra callback that prints and writes the ablation table when a sweep ends (configs/ablation/*.yaml)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from murre.benchmarks.harness import _json_default, merge_results
from murre.benchmarks.paper import paper_ablations
from murre.benchmarks.plots import ablation_bar_chart, scene_bar_chart
from murre.benchmarks.tables import ablation_table, collect_sweep, text_report, write_ablation_tables, write_benchmark_tables

try:
    from hydra.experimental.callback import Callback
except ImportError:  # pragma: no cover
    Callback = object  # type: ignore[misc,assignment]

__all__ = ["AblationTable", "BenchmarkTable", "write_sweep_table", "write_merged_tables"]


def write_sweep_table(sweep_dir: Path | str, name: str = "ablation") -> dict | None:
    """Collect every job's ``results.json`` below ``sweep_dir``; write ``<name>.csv/.md/.png`` there."""
    paths = write_ablation_tables(sweep_dir, name, paper_ablations())
    if paths is None:
        print(f"no results.json below {sweep_dir}")
        return None
    header, _, raw = ablation_table(collect_sweep(sweep_dir), paper_ablations())
    paths["png"] = ablation_bar_chart(header, raw, Path(sweep_dir) / f"{name}.png")
    print(f"written: {', '.join(str(p) for p in paths.values())}")
    return paths


class AblationTable(Callback):
    def __init__(self, name: str = "ablation") -> None:
        self.name = name

    def on_multirun_end(self, config: Any, **kwargs: Any) -> None:
        write_sweep_table(config.hydra.sweep.dir, self.name)


def write_merged_tables(sweep_dir: Path | str, plots: bool = True) -> dict[str, dict] | None:
    """Merge the jobs of a sweep that scored different scenes of one benchmark (and variant) into one table:
    ``<stem>.md/.csv/_results.json`` in ``sweep_dir`` (stem: ``<benchmark>[_<variant>]``).  Groups of one
    job (an ablation sweep: one job per variant) are left to :class:`AblationTable`.  Same result with any
    Hydra launcher (basic, submitit_local, submitit_slurm): it reads the jobs' ``results.json`` files."""

    groups: dict[tuple, list[dict]] = {}
    for r in collect_sweep(sweep_dir):
        if "merged_jobs" in r:  # an earlier merge written into the sweep folder
            continue
        groups.setdefault((r["benchmark"], r.get("variant")), []).append(r)
    out = {}
    for (bench, variant), results in groups.items():
        if len(results) < 2:
            continue
        merged = merge_results(results)
        stem = bench if variant is None else f"{bench}_{variant}"
        paths = write_benchmark_tables(merged, sweep_dir, stem)
        if plots:
            paths["bars"] = scene_bar_chart(merged, Path(sweep_dir) / f"{stem}_bars.png")
        res_path = Path(sweep_dir) / f"{stem}_results.json"
        res_path.write_text(json.dumps(merged, indent=2, default=_json_default))
        paths["results"] = res_path
        print(text_report(merged), flush=True)
        print(f"merged {len(results)} jobs: {', '.join(str(p) for p in paths.values())}", flush=True)
        out[stem] = paths
    return out or None


class BenchmarkTable(Callback):
    """At the end of a sweep over scenes (``-m scenes=a,b,c``), one table for all of them."""

    def __init__(self, plots: bool = True) -> None:
        self.plots = plots

    def on_multirun_end(self, config: Any, **kwargs: Any) -> None:
        write_merged_tables(config.hydra.sweep.dir, self.plots)
