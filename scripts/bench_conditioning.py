#!/usr/bin/env python
"""Conditioning speed: ms per view (normalise + k=3 KNN densification + distance map) at a given resolution,
for several point counts, next to the release's approach (a KD-tree query for every empty pixel).

    python scripts/bench_conditioning.py [--height 680 --width 1200] [--points 500 3000 20000] [--repeats 15]

The timed functions run interleaved, repeat after repeat, so that a change in machine speed during the run
(shared machines drift by tens of percent within minutes) affects all columns alike.  "total" is
``build_conditioning`` (what training and inference call), "knn" and "dist" its two maps alone, "reference"
the per-pixel KD-tree query; each is the median over the repeats, with the fastest repeat in brackets.
The speed-up compares medians taken in the same run; "total px/s" is the view's pixels over the total's
median (every pixel gets a value and a distance).  The logic is in ``murre.depth.bench``.
"""
import argparse


def main(argv=None) -> None:
    from murre.depth.bench import run_conditioning_benchmark

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--height", type=int, default=680)
    ap.add_argument("--width", type=int, default=1200)
    ap.add_argument("--points", type=int, nargs="+", default=[500, 3000, 20000])
    ap.add_argument("--k", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--no-reference", action="store_true")
    a = ap.parse_args(argv)
    run_conditioning_benchmark(a.height, a.width, a.points, a.k, a.repeats, reference=not a.no_reference)


if __name__ == "__main__":
    from murre.core.cli import run_main

    run_main(main, "no figures were printed")
