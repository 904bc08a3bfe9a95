#!/usr/bin/env python
"""Conditioning speed: ms per view (normalise + k=3 KNN densification + distance map) at a given resolution,
for several point counts, next to the release's approach (a KD-tree query for every empty pixel).

    python scripts/bench_conditioning.py [--height 680 --width 1200] [--points 500 3000 20000] [--repeats 5]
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


def timeit(fn, repeats):
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--height", type=int, default=680)
    ap.add_argument("--width", type=int, default=1200)
    ap.add_argument("--points", type=int, nargs="+", default=[500, 3000, 20000])
    ap.add_argument("--k", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-reference", action="store_true")
    a = ap.parse_args()
    import torch

    from murre.conditioning import build_conditioning, distance_map, knn_densify, knn_densify_reference

    rng = np.random.default_rng(0)
    print(f"conditioning at {a.width}x{a.height}, k={a.k}; torch threads {torch.get_num_threads()}, "
          f"{os.cpu_count()} CPUs; median of {a.repeats} runs, ms per view")
    hdr = f"{'points':>7} {'layout':>9} | {'total':>8} {'knn':>8} {'dist':>6} | {'reference knn':>13} {'speed-up':>8}"
    print(hdr)
    print("-" * len(hdr))
    for n in a.points:
        for layout in ("uniform", "clustered"):
            depth = sparse_points(a.height, a.width, n, layout, rng)
            valid = depth > 0
            vals = np.where(valid, depth / 10, 0).astype(np.float32)
            total = timeit(lambda: build_conditioning(depth, valid, k=a.k), a.repeats)
            knn = timeit(lambda: knn_densify(vals, valid, k=a.k), a.repeats)
            dist = timeit(lambda: distance_map(valid), a.repeats)
            if a.no_reference:
                ref_s, sp = "-", "-"
            else:
                ref = timeit(lambda: knn_densify_reference(vals, valid, k=a.k), max(1, a.repeats // 2))
                ref_s, sp = f"{ref:13.1f}", f"{ref / knn:7.1f}x"
            print(f"{int(valid.sum()):>7} {layout:>9} | {total:8.1f} {knn:8.1f} {dist:6.1f} | {ref_s:>13} {sp:>8}")


if __name__ == "__main__":
    main()
