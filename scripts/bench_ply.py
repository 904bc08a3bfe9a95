"""PLY writing: murre's streaming point writer and mesh writer vs Open3D's writers (time, peak memory, size).

    python scripts/bench_ply.py [--points 3000000] [--chunk 76800] [--faces 2000000] [--repeats 3]

Point fusion produces its points view by view (``--chunk`` points at a time, 320x240 by default): the
streaming writer appends each chunk to disk, Open3D needs the whole cloud in memory first (as float64).
Every variant runs in a fresh subprocess (so peak RSS is its own), the variants interleaved repeat after
repeat; the table shows medians (peak RSS above the process's RSS before writing).  The logic:
murre/fusion/bench_ply.py.
"""
from __future__ import annotations

import argparse
import os
import platform

from murre.core.cli import run_main
from murre.fusion.bench_ply import VARIANTS, run, table

__all__ = ["VARIANTS", "main"]  # (tests/test_fusion.py reads the variants from the script)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=3_000_000)
    ap.add_argument("--chunk", type=int, default=320 * 240)
    ap.add_argument("--faces", type=int, default=2_000_000)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args(argv)
    res = run(a.points, a.chunk, a.faces, a.repeats)
    print(f"PLY writing, {a.points} coloured points in chunks of {a.chunk}; mesh of {a.faces} faces; "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs; median of {a.repeats} interleaved runs")
    print("\n".join(table(res)))
    return 0

if __name__ == "__main__":
    run_main(main, "rerun the benchmark")
