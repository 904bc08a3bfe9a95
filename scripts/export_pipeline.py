#!/usr/bin/env python
"""Export a training checkpoint as a Murre pipeline folder: ``python scripts/export_pipeline.py CKPT OUT_DIR``.

The folder loads with ``MurrePipeline.from_pretrained(OUT_DIR)`` (and ``scripts/predict_depth.py``).
``--weights``: ``auto`` (the EMA average when the run kept one, else the training weights), ``ema`` or
``raw``.  ``--steps/--ensemble/--processing-resolution/--alignment`` set the stored inference defaults.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("--weights", choices=("auto", "ema", "raw"), default="auto")
    ap.add_argument("--steps", type=int, default=None, help="the stored num_inference_steps")
    ap.add_argument("--ensemble", type=int, default=None, help="the stored ensemble_size")
    ap.add_argument("--processing-resolution", type=int, default=None)
    ap.add_argument("--alignment", choices=("ransac", "least_squares", "none"), default=None)
    args = ap.parse_args(argv)
    from murre.depth.options import CHECKPOINT_KEYS
    from murre.training.export import export_pipeline

    given = {"num_inference_steps": args.steps, "ensemble_size": args.ensemble,
             "processing_resolution": args.processing_resolution, "alignment": args.alignment}
    over = {CHECKPOINT_KEYS[k]: v for k, v in given.items() if v is not None}  # the checkpoint's names
    try:
        out = export_pipeline(args.checkpoint, args.out_dir, weights=args.weights, **over)
    except (FileNotFoundError, ValueError, KeyError, RuntimeError) as e:
        print(f"error: {str(e).splitlines()[0] if str(e) else type(e).__name__}", file=sys.stderr)
        return 2
    print(f"wrote {out} (load it with MurrePipeline.from_pretrained)")
    return 0


if __name__ == "__main__":
    from murre.core.cli import run_main

    run_main(main, "nothing was written; rerun to export")
