#!/usr/bin/env python
"""Time and peak memory of whole reconstructions (scripts/reconstruct.py in fresh processes), two settings
side by side, repeats interleaved so that load from other jobs affects both alike.

    python scripts/bench_reconstruct.py caps           # one 8000x6000 image among 320x240 ones, and a scene
                                                       # of 12 views at 3072x2304: capped (default) vs uncapped
    python scripts/bench_reconstruct.py deterministic  # the demo scene (unknown poses): default vs deterministic=true

``caps`` compares the defaults (``depth.max_resolution`` / ``fusion.max_resolution`` 2048, points merged
per TSDF voxel) with ``depth.max_resolution=0 fusion.max_resolution=0 fusion.points.keep_all=true`` (the
behaviour before the caps).  The scenes are synthetic with known cameras; the large views are 320x240
renders upscaled (so the caps lose nothing here; the point is the cost).  Per run: wall time, peak RSS of
the process tree (``getrusage`` of the children), the depth folder's and points.ply's sizes, the points.
Each line is the median of ``--repeats`` runs.  The logic: murre/reconstruct/bench.py.
"""
from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from murre.core.bench import machine_line
from murre.core.cli import run_main
from murre.reconstruct.bench import RECONSTRUCT_CASES, SCENE_MODES, bench_reconstruct, reconstruct_table, temporary_root


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("case", choices=RECONSTRUCT_CASES)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--scenes", nargs="+", choices=SCENE_MODES, default=list(SCENE_MODES),
                    help="caps: which scenes (default both)")
    ap.add_argument("--keep", type=Path, help="build the scenes here (kept) instead of a temporary folder")
    a = ap.parse_args(argv)
    print(f"{machine_line()}; median of {a.repeats} run(s)")
    root = temporary_root("bench_reconstruct_", a.keep)
    try:
        results = bench_reconstruct(a.case, root, a.repeats, a.scenes, log=lambda s: print(s, flush=True))
    except RuntimeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print()
    print("\n".join(reconstruct_table(results)))
    if not a.keep:
        shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    run_main(main, "rerun the benchmark")
