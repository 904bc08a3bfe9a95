"""PLY writing: murre's streaming point writer and mesh writer vs Open3D's writers (time, peak memory, size);
``scripts/bench_ply.py`` parses the arguments and prints the table.

Point fusion produces its points view by view (``chunk`` points at a time, 320x240 by default): the streaming
writer appends each chunk to disk, Open3D needs the whole cloud in memory first (as float64).  Every variant runs
in a fresh process (:func:`run`: its peak RSS is its own), the variants interleaved repeat after repeat; the
table shows medians (peak RSS above the process's RSS before writing).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from typing import Sequence

import numpy as np

from murre.core.memory import peak_rss_bytes, rss_bytes
from murre.fusion.ply import PointStreamWriter, write_mesh_ply

__all__ = ["VARIANTS", "write_once", "run", "table"]

VARIANTS = ("murre points (streaming)", "open3d points", "murre mesh", "open3d mesh")


def write_once(variant: str, n: int, chunk: int, faces: int, out: str) -> dict:
    """One write by ``variant`` of ``n`` random coloured points (in chunks) or a mesh of ``faces`` faces, in this
    process: seconds, peak RSS above the RSS before writing (MB), file size (MB)."""
    import open3d as o3d

    rng = np.random.default_rng(0)
    if "points" in variant:
        chunks = [(rng.random((min(chunk, n - s), 3), np.float32), rng.random((min(chunk, n - s), 3), np.float32))
                  for s in range(0, n, chunk)]
    else:
        V = rng.random((faces // 2, 3), np.float32)
        F = rng.integers(0, len(V), (faces, 3), dtype=np.int32)
        C = rng.random((len(V), 3), np.float32)
    base = rss_bytes()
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
    return {"seconds": dt, "peak_mb": (peak_rss_bytes() - base) / 2 ** 20, "size_mb": os.path.getsize(out) / 2**20}


# one variant in a fresh interpreter, writing into a temporary folder: its peak memory is its own
_CHILD = ("import json, sys, tempfile; from pathlib import Path; from murre.fusion.bench_ply import write_once; "
          "a = json.loads(sys.argv[1]); d = tempfile.TemporaryDirectory(); "
          "print(json.dumps(write_once(a['variant'], a['n'], a['chunk'], a['faces'], str(Path(d.name) / 'out.ply'))));"
          " d.cleanup()")


def run(points: int, chunk: int, faces: int, repeats: int, variants: Sequence[str] = VARIANTS) -> dict[str, list[dict]]:
    """Every variant ``repeats`` times, interleaved, each in a fresh process: ``{variant: [write_once results]}``."""
    res: dict[str, list[dict]] = {v: [] for v in variants}
    for _ in range(repeats):
        for v in variants:
            arg = json.dumps({"variant": v, "n": points, "chunk": chunk, "faces": faces})
            r = subprocess.run([sys.executable, "-c", _CHILD, arg], capture_output=True, text=True, check=True)
            res[v].append(json.loads(r.stdout.strip().splitlines()[-1]))
    return res


def table(res: dict[str, list[dict]]) -> list[str]:
    """The markdown table of :func:`run`'s results (medians)."""
    lines = ["| writer | time (s) | peak RSS above start (MB) | file (MB) |", "|---|---|---|---|"]
    for v, rs in res.items():
        med = {k: float(np.median([r[k] for r in rs])) for k in ("seconds", "peak_mb", "size_mb")}
        lines.append(f"| {v} | {med['seconds']:.2f} | {med['peak_mb']:.0f} | {med['size_mb']:.0f} |")
    return lines
