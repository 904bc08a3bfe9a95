#!/usr/bin/env python
"""Write a deterministic synthetic scene (images, GT depth, GT cameras, GT mesh) to OUT_DIR.

    python scripts/make_synthetic_scene.py OUT_DIR [--seed N] [--views N] [--width W --height H]
        [--kind room|object] [--known-cameras]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from murre.scene.synthetic import SCENE_KINDS, SyntheticSceneConfig, check_scene_fits, generate_scene


def count(text: str) -> int:
    """A whole number, also written as a float (``1e6``)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not v.is_integer():
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number")
    return int(v)


def main(argv: list[str] | None = None) -> int:
    defaults = SyntheticSceneConfig()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("--seed", type=int, default=defaults.seed)
    ap.add_argument("--views", type=count, default=defaults.num_views)
    ap.add_argument("--width", type=count, default=defaults.width)
    ap.add_argument("--height", type=count, default=defaults.height)
    ap.add_argument("--kind", choices=SCENE_KINDS, default=defaults.kind)
    ap.add_argument("--objects", type=int, default=defaults.num_objects)
    ap.add_argument("--known-cameras", action="store_true",
                    help="also write the GT cameras as the scene's known-camera model sparse/0")
    args = ap.parse_args(argv)
    cfg = SyntheticSceneConfig(seed=args.seed, kind=args.kind, num_views=args.views, width=args.width,
                               height=args.height, num_objects=args.objects,
                               write_known_cameras=args.known_cameras)
    t0 = time.perf_counter()
    try:
        cfg.validate()
        check_scene_fits(cfg, args.out_dir, f"--views {args.views} --width {args.width} --height {args.height}")
        scene = generate_scene(args.out_dir, cfg)
    except (ValueError, FileExistsError, RuntimeError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    n_obj = sum(1 for o in scene.scene_info["objects"]
                if o["type"] not in ("floor", "ceiling", "ground") and not o["type"].startswith("wall"))
    print(f"{scene.root}: {cfg.kind} scene, seed {cfg.seed}, {len(scene.views)} views {cfg.width}x{cfg.height}, "
          f"{n_obj} objects, known cameras {'yes' if cfg.write_known_cameras else 'no'}, "
          f"{time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    from murre.core.cli import run_main

    run_main(main, "rerun to generate again")
