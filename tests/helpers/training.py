"""Test helpers: compose the training configs without a Hydra run, and the
small synthetic data of ``experiment=debug``."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

__all__ = ["compose", "debug_overrides", "prepare_debug_data"]


def compose(overrides: Sequence[str] = (), config_name: str = "train"):
    """The composed (unresolved) config, as ``scripts/train.py`` would see it with these overrides.
    Pass ``paths.output_dir=...`` (otherwise it needs a Hydra run)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    from murre.training.config import CONFIG_DIR, register_resolvers, repo_root

    os.environ.setdefault("MURRE_ROOT", repo_root())
    register_resolvers()
    with initialize_config_dir(str(CONFIG_DIR), version_base="1.3"):
        return hydra_compose(config_name, overrides=list(overrides))


def debug_overrides(data_dir: Path | str, output_dir: Path | str, *extra: str) -> list[str]:
    """Overrides for a fast, quiet CPU run of ``experiment=debug`` in temporary folders."""
    return ["experiment=debug", f"paths.data_dir={data_dir}", f"paths.output_dir={output_dir}",
            f"paths.log_dir={Path(output_dir) / 'logs'}", "threads=1", "logger=none", *extra]


def prepare_debug_data(data_dir: Path | str) -> None:
    """Render and triangulate the debug scenes once (idempotent: later calls reuse them)."""
    from hydra.utils import instantiate

    cfg = compose(debug_overrides(data_dir, Path(data_dir) / "_out"))
    dm = instantiate(cfg.data)
    for src in dm.sources():
        src.prepare(log=lambda s: None)
