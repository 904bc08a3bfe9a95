#!/usr/bin/env python
"""Predict Murre depth for every view of a scene (resumable; see murre/depth/predict.py for the files).

    python scripts/predict_depth.py SCENE_DIR model.checkpoint=PATH [key=value ...] [--image-dir DIR] [--names NAME ...]
    python scripts/predict_depth.py /data/scene model.checkpoint=/models/murre model.num_inference_steps=10 model.ensemble_size=5

The options are reconstruct's (configs/reconstruct.yaml, the same keys and defaults, so this script and the
depth stage of scripts/reconstruct.py build the same model): ``model.*`` (configs/model/murre.yaml;
``model.checkpoint`` defaults to $MURRE_CHECKPOINT), ``depth.max_resolution`` (longer side of the depth maps;
larger images are downscaled first; 0: full size), ``depth.barrier_timeout_s`` (under a launcher: how long a
process waits for the others at a meeting point), ``work_dir`` (default SCENE_DIR/murre), ``progress=false``
(no progress bar) and ``force=[depth]`` (recompute finished views); other keys are accepted and not used.

Images come from the SfM stage's pinhole/undistorted image folder (``murre.sfm.load_sfm(work_dir)``), per-view
points from ``WORK/sparse/<name>.npz``.  ``--image-dir DIR`` skips the SfM lookup: the views are then the
``.npz`` files under ``WORK/sparse``; ``--names`` predicts only those views.

A view is skipped only when its depth was written by the same checkpoint (its files' sizes and mtimes) with
the same settings; anything else is recomputed.  A prediction with NaN/inf values (corrupt weights) stops the
run with an error naming the checkpoint, before that batch is written.  Bad input (no SfM run, no checkpoint,
unknown views, a broken checkpoint) stops with a one-line error and exit code 2.

Across processes and nodes (one per GPU; the views are split with accelerate's state, each process writes
its own views, finished views are skipped on a rerun):
    accelerate launch --multi_gpu --num_processes 8 scripts/predict_depth.py /data/scene model.checkpoint=/models/murre
    torchrun --nproc-per-node 8 scripts/predict_depth.py /data/scene model.checkpoint=/models/murre

Deprecated (they work until murre 0.2 and print the key=value to use): ``--checkpoint PATH`` and the other model
flags (``--num-inference-steps N`` is ``model.num_inference_steps=N``), ``--work-dir``, ``--max-resolution``,
``--barrier-timeout-s``, ``--overwrite`` (``force=[depth]``), ``--quiet`` (``progress=false``).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

from murre.core.cli import deprecated, is_override, quote_override, run_main
from murre.reconstruct import load_config, options_from_argv
from murre.reconstruct.predict_depth import predict_depth

USAGE = "python scripts/predict_depth.py SCENE_DIR model.checkpoint=PATH [key=value ...]"
PATH_KEYS = ("model.checkpoint", "work_dir")
FLAGS = {"--work-dir": "work_dir", "--max-resolution": "depth.max_resolution",
         "--barrier-timeout-s": "depth.barrier_timeout_s"}  # + --<model key>: model.<key> (deprecated)
SWITCHES = {"--overwrite": "force=[depth]", "--quiet": "progress=false"}


def model_keys() -> list[str]:
    """The model group's keys (configs/model/murre.yaml), the names of the deprecated model flags."""
    return list(load_config(["scene=/"]).model)


def _value(key: str, text: str) -> str:
    """An old flag's value as an override value, read as the flag read it (YAML: 10 -> int, null -> None)."""
    if key in PATH_KEYS:
        return quote_override(text)
    try:
        v = yaml.safe_load(text)
    except yaml.YAMLError:
        v = text
    if v is None or isinstance(v, bool):
        return {None: "null", True: "true", False: "false"}[v]
    return text if isinstance(v, (int, float)) else quote_override(text)


def parse(argv: list[str]) -> tuple[Path, object, argparse.Namespace]:
    """``(scene_dir, RunOptions, args)`` (args: ``image_dir``, ``names``): the key=value words are overrides of
    reconstruct's config, wherever they stand; the deprecated flags become overrides too (one line each on
    stderr).  Raises ConfigError (one line) for a bad key or value."""
    overrides = [a for a in argv if is_override(a)]
    ap = argparse.ArgumentParser(prog="predict_depth.py", usage=f"{USAGE} [--image-dir DIR] [--names NAME ...]",
                                 description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene_dir", type=Path, help="scene folder")
    ap.add_argument("--image-dir", type=Path, help="images folder instead of the SfM stage's")
    ap.add_argument("--names", nargs="+", help="only these views")
    old = ap.add_argument_group("deprecated flags (until murre 0.2; each prints the key=value to use)")
    rest = [a for a in argv if not is_override(a)]
    plain = all(not a.startswith("-") or a.split("=")[0] in ("--image-dir", "--names") for a in rest)
    flags = {**FLAGS, **({} if plain else {f"--{k.replace('_', '-')}": f"model.{k}" for k in model_keys()})}
    for flag, key in flags.items():
        old.add_argument(flag, dest=key, default=argparse.SUPPRESS, metavar="V", help=f"{key}=V")
    for flag, override in SWITCHES.items():
        old.add_argument(flag, dest=override, action="store_true", default=argparse.SUPPRESS, help=override)
    args = ap.parse_args(rest)
    given = {k: v for k, v in vars(args).items() if k not in ("scene_dir", "image_dir", "names")}
    old_overrides = []
    for flag in [*flags, *SWITCHES]:
        key = flags.get(flag) or SWITCHES[flag]
        if key in given:
            ov = key if flag in SWITCHES else f"{key}={_value(key, given[key])}"
            print(deprecated(flag, ov), file=sys.stderr)
            old_overrides.append(ov)
    # the old flags first: a key=value given as well wins
    scene_dir, opts = options_from_argv([str(args.scene_dir), *old_overrides, *overrides], USAGE)
    return scene_dir, opts, args


def main(argv: list[str] | None = None) -> int:
    scene_dir, opts, args = parse(sys.argv[1:] if argv is None else argv)
    done = predict_depth(scene_dir, opts, image_dir=args.image_dir, names=args.names,
                         log=lambda s: print(s, flush=True))
    return 0 if done else 1


if __name__ == "__main__":
    run_main(main, "finished views are kept; rerun to resume")
