"""Hydra callback that prints and writes the ablation table when a sweep ends (configs/ablation/*.yaml)."""
from __future__ import annotations

from pathlib import Path
from typing import Any

try:
    from hydra.experimental.callback import Callback
except ImportError:  # pragma: no cover
    Callback = object  # type: ignore[misc,assignment]

__all__ = ["AblationTable", "write_sweep_table"]


def write_sweep_table(sweep_dir: Path | str, name: str = "ablation") -> dict | None:
    """Collect every job's ``results.json`` below ``sweep_dir``; write ``<name>.csv/.md/.png`` there."""
    from murre.evaluation.paper import paper_ablations
    from murre.evaluation.plots import ablation_bar_chart
    from murre.evaluation.tables import ablation_table, collect_sweep, write_ablation_tables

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
