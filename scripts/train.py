#!/usr/bin/env python
"""Train Murre (Hydra): ``python scripts/train.py [experiment=paper|tiny_synthetic|debug] [overrides]``.

Configs live in ``configs/`` (``train.yaml`` + groups); see ``docs/training.md``.  Multi-GPU:
``trainer=ddp trainer.devices=8``; SLURM: run under ``srun`` with ``trainer.num_nodes=N``.
Resume: ``ckpt_path=outputs/.../checkpoints/last.ckpt``.  Exit status 1 with a one-line message when
the loss becomes NaN/inf (a checkpoint of the last good state is saved first); exit status 2 with a one-line
message naming the key or file for a bad option, checkpoint or data folder.  Paths given here (ckpt_path=,
paths.*=, ...) are taken verbatim, never interpolated.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import hydra

from murre.core.schema import verbatim_overrides
from murre.training.config import PATH_KEYS, register_resolvers, train_options

REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("MURRE_ROOT", str(REPO))
register_resolvers()


def _data_error(e: BaseException):
    """The one-line error behind ``e`` (a :class:`murre.core.errors.UsageError`: a bad option, checkpoint or
    scene; or a :class:`murre.datasets.base.DataError`), which Hydra or OmegaConf may have wrapped."""
    from murre.core.errors import UsageError
    from murre.datasets.base import DataError

    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, (UsageError, DataError)):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


def _one_line(e: BaseException) -> None:
    """Exit 2 with the one-line message of a usage or data error behind ``e``; re-raise anything else (a bug)."""
    de = _data_error(e)
    if de is None:
        raise e
    print(f"error: {str(de).splitlines()[0]}", file=sys.stderr, flush=True)
    sys.exit(2)


@hydra.main(config_path=str(REPO / "configs"), config_name="train", version_base="1.3")
def main(cfg) -> None:
    try:  # the schema first: a misspelt key or a bad value is one line before torch and Lightning load (~10 s)
        train_options(cfg)
    except Exception as e:  # noqa: BLE001 - data problems become one line; anything else is a bug
        _one_line(e)
    from murre.training.run import NonFiniteLossError, run

    try:
        run(cfg)
    except NonFiniteLossError as e:
        print(f"error: {e}", file=sys.stderr, flush=True)
        sys.exit(1)
    except Exception as e:  # noqa: BLE001 - data problems become one line; anything else is a bug
        _one_line(e)


if __name__ == "__main__":
    from murre.core.cli import run_main

    sys.argv = [sys.argv[0]] + verbatim_overrides(sys.argv[1:], PATH_KEYS)  # paths are data, never interpolated
    run_main(main, "the last checkpoint is kept; resume with ckpt_path=.../last.ckpt")
