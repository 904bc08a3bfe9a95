#!/usr/bin/env python
"""Fusion speed and memory, each stage's time beside its work (pixels, checks, voxels) and rate.

    python scripts/bench_fusion.py [--views 20 200] [--width 320] [--height 240] [--voxel 0.02]
    python scripts/bench_fusion.py --work-dir WORK [--repeats 2] [--methods tsdf points points_full]

Without ``--work-dir``: for each view count a synthetic room is rendered (the same room: more views = a
denser camera ring over the same surfaces), its exact depth maps are written as depth files, and each fusion
runs in a fresh process that reports its peak RSS (VmHWM), its RSS after the imports, the time and the work.

With ``--work-dir``: the fusions of a reconstruction's work folder (its depth, SfM and the fusion stage's
default options), interleaved: TSDF, point fusion at the output's resolution, point fusion with
``keep_all`` (every pixel checked); then the output-resolution cloud against the full-resolution one merged
per voxel (counts, Chamfer distance in voxels).  The logic is in ``murre.fusion.bench`` (the work folder is
read as its fusion stage reads it, ``murre.fusion.work``).
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path


def main(argv=None) -> int:
    from murre.core.bench import machine_line, print_table
    from murre.fusion import bench

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, nargs="+", default=[20, 200])
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--voxel", type=float, default=0.02, help="TSDF and point voxel (metres; the room is ~5 m)")
    ap.add_argument("--max-blocks", type=int, default=None, help="also run the chunked TSDF with this chunk size")
    ap.add_argument("--methods", nargs="+", choices=["tsdf", "points", "points_full"],
                    help="default: tsdf points (rooms), tsdf points points_full (--work-dir)")
    ap.add_argument("--native", action="store_true", help="TSDF without per-pixel weights (Open3D's integration)")
    ap.add_argument("--keep", type=Path, help="render into this folder (kept) instead of a temporary one")
    ap.add_argument("--work-dir", type=Path, help="benchmark the fusions of this reconstruction work folder")
    ap.add_argument("--repeats", type=int, default=1, help="--work-dir: interleaved rounds (median reported)")
    ap.add_argument("--threads", type=int, default=None,
                    help="--work-dir: point fusion threads (default: the stage's, every CPU); the TSDF's: OMP_NUM_THREADS")
    ap.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--method", default="tsdf", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        print(json.dumps(bench.rss_worker(a.worker, a.method, a.voxel, a.max_blocks, not a.native)))
        return 0
    print(machine_line(), flush=True)
    if a.work_dir:
        with tempfile.TemporaryDirectory(prefix="bench_fusion_") as tmp:
            rows, cmp = bench.fusion_work_dir_benchmark(a.work_dir, Path(tmp), a.methods or ["tsdf", "points", "points_full"],
                                                        a.repeats, a.threads)
        print()
        print_table(rows, bench.FUSION_WORK_DIR_COLUMNS, f"{machine_line()}; median of {a.repeats} interleaved round(s)")
        if cmp:
            print(f"\noutput resolution vs full resolution merged per voxel ({cmp['voxel']:.4g}): "
                  f"{cmp['points']} vs {cmp['full_points']} points (ratio {cmp['count_ratio']:.4f}), Chamfer "
                  f"{cmp['chamfer_voxels']:.3f} voxel (fast->full {cmp['fast_to_full_voxels']:.3f}, full->fast "
                  f"{cmp['full_to_fast_voxels']:.3f}), {100 * cmp['checked_fraction']:.1f} % of the pixels checked")
        return 0
    rows = bench.rss_benchmark(a.views, a.width, a.height, a.voxel, a.methods or ["tsdf", "points"], a.max_blocks,
                               a.native, a.keep, Path(__file__).resolve())
    print()
    print_table(rows, bench.RSS_COLUMNS, machine_line())
    return 0


if __name__ == "__main__":
    from murre.core.cli import run_main

    run_main(main, "rerun the benchmark")
