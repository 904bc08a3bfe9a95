#!/usr/bin/env python
"""Reconstruct a scene folder end to end: images -> SfM -> sparse depth -> depth -> alignment -> fusion -> mesh.

    python scripts/reconstruct.py SCENE_DIR [key=value ...]
    python scripts/reconstruct.py SCENE_DIR model.checkpoint=/models/murre fusion=coarse depth.num_processes=2

Hydra config: configs/reconstruct.yaml (groups sfm/, depth/, fusion/, evaluation/, report/, model/); see
docs/reconstruct.md.  Bad input stops with a one-line "error: ..." naming the file and exit code 2.  Relative
paths are relative to the folder the command runs in, also with ``hydra.job.chdir=true`` (Hydra's output
folder then only holds Hydra's own files).
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.utils import get_original_cwd

from murre.core.cli import quote_override, run_main, usage_errors
from murre.reconstruct import command_line_overrides, reconstruct, register_configs

REPO = Path(__file__).resolve().parents[1]


def _rewrite_argv(argv: list[str]) -> list[str]:
    """The first argument that is neither an option nor key=value is the scene folder; paths (the scene,
    work_dir=, model.checkpoint=, ...) are kept verbatim, never interpolated (murre.reconstruct.PATH_KEYS)."""
    out, seen = [], False
    for a in argv:
        if not seen and not a.startswith("-") and ("=" not in a or Path(a).exists()):
            out.append(f"scene={quote_override(a)}")
            seen = True
        else:
            out.append(a)
    return command_line_overrides(out)


def main() -> None:
    register_configs()  # the config groups' schemas (their defaults) live in the dataclasses

    @hydra.main(config_path=str(REPO / "configs"), config_name="reconstruct", version_base=None)
    def _app(cfg) -> None:
        if HydraConfig.get().job.chdir:  # paths on the command line are the caller's: relative to where it ran
            os.chdir(get_original_cwd())
        with usage_errors():  # one line naming the file or key, exit 2
            reconstruct(None, cfg)

    sys.argv = [sys.argv[0]] + _rewrite_argv(sys.argv[1:])
    _app()


if __name__ == "__main__":
    run_main(main)  # SIGTERM/SIGHUP/Ctrl-C: the lock is released, exit 128 + signal with one line
