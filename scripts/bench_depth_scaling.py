#!/usr/bin/env python
"""Views per second of the depth stage with 1 and 2 processes on CPU (a tiny Murre checkpoint), and of the
fusion of 200 views: how the stages scale (a benchmark, not a test).

    python scripts/bench_depth_scaling.py [--views 24] [--repeats 3] [--fusion-views 200] [--skip-fusion]

Depth: a synthetic object scene with known cameras goes through SfM once; then, interleaved ``--repeats``
times, its depth stage is recomputed (``force``) by one process without a launcher and by 2 processes under
``accelerate launch`` (gloo), each a fresh ``python`` process.  Reported: the stage time on rank 0 (model
loading + every view, from the first barrier to the last; views / s = views / that time) and the wall time
of the whole command (interpreter start, imports, torchrun).  Medians of the repeats.  Every run's depth
files are checked identical to the first run's.
Fusion: a synthetic room rendered with ``--fusion-views`` views (``--fusion-size``, 320x240); its exact depth
maps, with an uncertainty map beside each, are fused by the TSDF with per-pixel uncertainty weights (2 cm voxels,
otherwise reconstruct's default options), by the TSDF with Open3D's native integration (no per-pixel weights)
and by the point fusion, each in this process, interleaved ``--fusion-repeats`` times.
The logic: murre/reconstruct/bench.py.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

from murre.core.bench import machine_line
from murre.core.cli import run_main
from murre.reconstruct.bench import bench_depth, bench_fusion, scaling_table


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not WIDTHxHEIGHT") from None
    return w, h


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=24, help="views of the depth benchmark's scene")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--fusion-views", type=int, default=200)
    ap.add_argument("--fusion-repeats", type=int, default=1)
    ap.add_argument("--skip-fusion", action="store_true")
    ap.add_argument("--fusion-size", default="320x240", help="WIDTHxHEIGHT of the fusion views")
    ap.add_argument("--fusion-voxel", type=float, default=0.02, help="TSDF voxel (scene units: the room is about 4 m)")
    ap.add_argument("--skip-depth", action="store_true")
    a = ap.parse_args(argv)
    w, h = _size(a.fusion_size)
    log = lambda s: print(s, flush=True)  # noqa: E731
    rows = []
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="bench_depth_scaling_") as tmp:
        try:
            if not a.skip_depth:
                rows += bench_depth(Path(tmp), a.views, a.repeats, log=log)
            if not a.skip_fusion:
                rows += bench_fusion(Path(tmp), a.fusion_views, a.fusion_repeats, w, h, a.fusion_voxel, log=log)
        except RuntimeError as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
    print(f"\n{machine_line()}; OMP_NUM_THREADS=1 per depth process; tiny Murre checkpoint (1 step, ensemble 2, "
          f"processing resolution 64, fp32); fusion views {a.fusion_size}, TSDF voxel {a.fusion_voxel:g}; medians of "
          f"{a.repeats} (depth) / {a.fusion_repeats} (fusion) run(s); load average (1/5/15 min) "
          f"{'/'.join(f'{x:.1f}' for x in load0)} at the start, {'/'.join(f'{x:.1f}' for x in os.getloadavg())} at the end\n")
    print("\n".join(scaling_table(rows)))
    return 0


if __name__ == "__main__":
    run_main(main, "rerun the benchmark")
