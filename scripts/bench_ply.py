"""PLY writing: murre's streaming point writer and mesh writer vs Open3D's writers (time, peak memory, size).

    python scripts/bench_ply.py [--points 3000000] [--chunk 76800] [--faces 2000000] [--repeats 3]

Point fusion produces its points view by view (``--chunk`` points at a time, 320x240 by default): the
streaming writer appends each chunk to disk, Open3D needs the whole cloud in memory first (as float64).
Every variant runs in a fresh subprocess (so peak RSS is its own), the variants interleaved repeat after
repeat; the table shows medians (peak RSS above the process's RSS before writing).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = ("murre points (streaming)", "open3d points", "murre mesh", "open3d mesh")


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _peak_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _child(variant: str, n: int, chunk: int, faces: int, out: str) -> dict:
    import time

    import open3d as o3d

    from murre.fusion.ply import PointStreamWriter, write_mesh_ply

    rng = np.random.default_rng(0)
    if "points" in variant:
        chunks = [(rng.random((min(chunk, n - s), 3), np.float32), rng.random((min(chunk, n - s), 3), np.float32))
                  for s in range(0, n, chunk)]
    else:
        V = rng.random((faces // 2, 3), np.float32)
        F = rng.integers(0, len(V), (faces, 3), dtype=np.int32)
        C = rng.random((len(V), 3), np.float32)
    base = _rss_mb()
    t0 = time.perf_counter()
    if variant == "murre points (streaming)":
        with PointStreamWriter(out, colors=True) as w:
            for P, C in chunks:
                w.add(P, C)
    elif variant == "open3d points":
        pc = o3d.geometry.PointCloud()
        pc.points = o3d.utility.Vector3dVector(np.concatenate([p for p, _ in chunks]).astype(np.float64))
        pc.colors = o3d.utility.Vector3dVector(np.concatenate([c for _, c in chunks]).astype(np.float64))
        o3d.io.write_point_cloud(out, pc, write_ascii=False)
    elif variant == "murre mesh":
        write_mesh_ply(out, V, F, C)
    else:
        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V.astype(np.float64)),
                                      o3d.utility.Vector3iVector(F))
        m.vertex_colors = o3d.utility.Vector3dVector(C.astype(np.float64))
        o3d.io.write_triangle_mesh(out, m, write_ascii=False)
    dt = time.perf_counter() - t0
    return {"seconds": dt, "peak_mb": _peak_mb() - base, "size_mb": os.path.getsize(out) / 2**20}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=3_000_000)
    ap.add_argument("--chunk", type=int, default=320 * 240)
    ap.add_argument("--faces", type=int, default=2_000_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        with tempfile.TemporaryDirectory() as d:
            print(json.dumps(_child(a.child, a.points, a.chunk, a.faces, str(Path(d) / "out.ply"))))
        return 0
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    res: dict[str, list[dict]] = {v: [] for v in VARIANTS}
    for _ in range(a.repeats):
        for v in VARIANTS:
            r = subprocess.run([sys.executable, __file__, "--child", v, "--points", str(a.points), "--chunk", str(a.chunk),
                                "--faces", str(a.faces)], capture_output=True, text=True, env=env, check=True)
            res[v].append(json.loads(r.stdout.strip().splitlines()[-1]))
    print(f"PLY writing, {a.points} coloured points in chunks of {a.chunk}; mesh of {a.faces} faces; "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs; median of {a.repeats} interleaved runs")
    print("| writer | time (s) | peak RSS above start (MB) | file (MB) |")
    print("|---|---|---|---|")
    for v in VARIANTS:
        med = {k: float(np.median([r[k] for r in res[v]])) for k in ("seconds", "peak_mb", "size_mb")}
        print(f"| {v} | {med['seconds']:.2f} | {med['peak_mb']:.0f} | {med['size_mb']:.0f} |")
    return 0


if __name__ == "__main__":
    from murre.core.cli import run_main

    run_main(main, "rerun the benchmark")
