#!/usr/bin/env python
"""Compute every training frame's sparse SfM points once, resumable per scene.

    python scripts/prepare_training_data.py data=paper paths.hypersim=/data/hypersim paths.kenburns=/data/kb
    python scripts/prepare_training_data.py experiment=tiny_synthetic          # render + triangulate
    python scripts/prepare_training_data.py data=hypersim --shard 3/8          # scenes i with i % 8 == 3

Arguments other than the options below are Hydra overrides of ``configs/train.yaml`` (the same configs
training uses, so the paths agree).  Per source: Hypersim -> tone-mapped images + the provided cameras ->
triangulation; 3D Ken Burns -> full SfM per sequence; scene folders / synthetic scenes -> SfM (known poses
when ``sparse/0`` exists).  A scene with an up-to-date marker (``<work>/prep.json``) is skipped; a failed
one is recorded in ``prep_failed.json`` and skipped until ``--force``.
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("MURRE_ROOT", str(REPO))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Prepare training data (sparse SfM points per frame).")
    ap.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. data=paper paths.hypersim=/data/hypersim")
    ap.add_argument("--force", action="store_true", help="redo scenes that are already prepared or failed")
    ap.add_argument("--only", action="append", default=None, help="only this source (by its name); repeatable")
    ap.add_argument("--shard", default="0/1", help="K/N: only scenes with index %% N == K")
    args = ap.parse_args(argv)
    k, n = (int(x) for x in args.shard.split("/"))
    if not 0 <= k < n:
        ap.error("--shard must be K/N with 0 <= K < N")

    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    from murre.training.config import CONFIG_DIR, register_resolvers

    register_resolvers()
    with initialize_config_dir(str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("train", overrides=list(args.overrides) + ["paths.output_dir=" + str(REPO / "outputs")])
    dm = instantiate(cfg.data)
    total = time.perf_counter()
    for src in dm.sources():
        if args.only and src.name not in args.only:
            continue
        t0 = time.perf_counter()
        print(f"== {src.name} ({type(src).__name__})", flush=True)
        stats = src.prepare(log=lambda s: print(s, flush=True), force=args.force, shard=(k, n))
        print(f"== {src.name}: {stats}; {len(src.frames())} usable frames ({time.perf_counter() - t0:.1f} s)", flush=True)
    print(f"done in {time.perf_counter() - total:.1f} s")
    return 0


if __name__ == "__main__":
    from murre.core.cli import run_main

    run_main(main, "prepared scenes are kept; rerun to resume")
