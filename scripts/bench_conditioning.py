#!/usr/bin/env python
"""Conditioning speed: ms per view (normalise + k=3 KNN densification + distance map) at a given resolution,
for several point counts, next to the release's approach (a KD-tree query for every empty pixel).

    python scripts/bench_conditioning.py [--height 680 --width 1200] [--points 500 3000 20000] [--repeats 15]

The timed functions run interleaved, repeat after repeat, so that a change in machine speed during the run
(shared machines drift by tens of percent within minutes) affects all columns alike.  "total" is
``build_conditioning`` (what training and inference call), "knn" and "dist" its two maps alone, "reference"
the per-pixel KD-tree query; each is the median over the repeats, with the fastest repeat in brackets.
The speed-up compares medians taken in the same run.
"""
import argparse
import os
import time

import numpy as np


def sparse_points(H, W, n, layout, rng):
    if layout == "uniform":
        idx = rng.choice(H * W, n, replace=False)
        ys, xs = np.divmod(idx, W)
    else:  # SfM-like: points clustered on textured regions
        c = rng.uniform([0, 0], [W, H], (40, 2))
        p = np.round(c[rng.integers(0, 40, n)] + rng.normal(0, 0.06 * W, (n, 2))).astype(int)
        p = np.clip(p, 0, [W - 1, H - 1])
        xs, ys = p[:, 0], p[:, 1]
    depth = np.zeros((H, W), np.float32)
    depth[ys, xs] = rng.uniform(1.0, 10.0, xs.size)
    return depth


def time_interleaved(fns, repeats, reference_every=3):
    """Median and minimum ms of each function, the functions interleaved; 'reference' runs every few repeats."""
    for fn in fns.values():
        fn()
    times = {name: [] for name in fns}
    for r in range(repeats):
        for name, fn in fns.items():
            if name == "reference" and r % reference_every:
                continue
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: (1e3 * float(np.median(ts)), 1e3 * float(np.min(ts))) for name, ts in times.items()}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--height", type=int, default=680)
    ap.add_argument("--width", type=int, default=1200)
    ap.add_argument("--points", type=int, nargs="+", default=[500, 3000, 20000])
    ap.add_argument("--k", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--no-reference", action="store_true")
    a = ap.parse_args()

    from murre.depth.conditioning import build_conditioning, distance_map
    from murre.depth.knn import knn_densify, knn_densify_reference

    rng = np.random.default_rng(0)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"conditioning at {a.width}x{a.height}, k={a.k}; {os.cpu_count()} CPUs, load average {load:.2f}; "
          f"median (fastest) of {a.repeats} interleaved runs, ms per view")
    hdr = (f"{'points':>7} {'layout':>9} | {'total':>13} {'knn':>13} {'dist':>11} | "
           f"{'reference knn':>15} {'speed-up':>8}")
    print(hdr)
    print("-" * len(hdr))
    for n in a.points:
        for layout in ("uniform", "clustered"):
            depth = sparse_points(a.height, a.width, n, layout, rng)
            valid = depth > 0
            vals = np.where(valid, depth / 10, 0).astype(np.float32)
            fns = {
                "total": lambda: build_conditioning(depth, valid, knn_k=a.k),
                "knn": lambda: knn_densify(vals, valid, k=a.k),
                "dist": lambda: distance_map(valid),
            }
            if not a.no_reference:
                fns["reference"] = lambda: knn_densify_reference(vals, valid, k=a.k)
            t = time_interleaved(fns, a.repeats)

            def cell(name, width):
                med, best = t[name]
                return f"{med:{width - 8}.1f} ({best:5.1f})"

            if a.no_reference:
                ref_s, sp = f"{'-':>15}", f"{'-':>8}"
            else:
                ref_s, sp = cell("reference", 15), f"{t['reference'][0] / t['knn'][0]:7.1f}x"
            print(f"{int(valid.sum()):>7} {layout:>9} | {cell('total', 13)} {cell('knn', 13)} {cell('dist', 11)} | "
                  f"{ref_s} {sp}", flush=True)


if __name__ == "__main__":
    from murre.core.cli import run_main

    run_main(main, "no figures were printed")
