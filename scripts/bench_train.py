#!/usr/bin/env python
"""Benchmark one Murre training step: samples/s and peak memory, full SD2-size UNet (random weights).

Each configuration runs in a fresh process (murre/training/bench.py says what a step is); options combine:

    fp32              float32 everywhere
    bf16              bf16 autocast (Lightning's "bf16-mixed"), frozen VAE cast to bf16
    +cl               channels-last memory format
    +gc               gradient checkpointing
    +ema              EMA of the UNet weights (float32 shadow)

Examples:
    python scripts/bench_train.py                                   # CPU: 192x256, batch 1
    python scripts/bench_train.py --device cuda --batch 16          # GPU: 384x512 (the paper's per-GPU batch)

Reference (the paper): 8 A100, batch 128, ~25 h for 50 epochs of 86.4k frames = ~6 samples/s per GPU.
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from murre.core.cli import run_main
from murre.training.bench import DEFAULT_CONFIGS, StepBench, parse_config, run


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Training-step benchmark (samples/s, peak memory).")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--model", choices=("sd2", "tiny"), default="sd2")
    ap.add_argument("--height", type=int, default=None)
    ap.add_argument("--width", type=int, default=None)
    ap.add_argument("--batch", type=int, default=None)
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--configs", nargs="+", default=list(DEFAULT_CONFIGS))
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = ap.parse_args(argv)
    for c in args.configs:
        try:
            parse_config(c)
        except ValueError as e:
            ap.error(str(e))
    bench = StepBench(device=args.device, model=args.model, height=args.height, width=args.width, batch=args.batch,
                      steps=args.steps, warmup=args.warmup, threads=args.threads)
    results = run(args.configs, bench, log=lambda s: print(s, flush=True))
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 1 if any("error" in r for r in results) else 0


if __name__ == "__main__":
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    run_main(main, "rerun the benchmark")
