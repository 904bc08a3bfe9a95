#!/usr/bin/env python
"""Peak memory (RSS) and time of the fusion vs the number of views: streaming means the volume, not the views.

    python scripts/bench_fusion.py [--views 20 200] [--width 320] [--height 240] [--voxel 0.02]

For each view count a synthetic room is rendered (the same room: more views = a denser camera ring over the
same surfaces), its exact depth maps are written as depth files, and each fusion runs in a fresh process
that reports its peak RSS (VmHWM), its RSS after the imports, and the time.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _rss_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return -1


def _worker(folder: Path, method: str, voxel: float, max_blocks: int | None, weighted: bool = True) -> None:
    import numpy as np

    from murre.fusion import FusionView, PointFusionOptions, TsdfOptions, fuse_points, fuse_tsdf, scene_bounds

    doc = json.loads((folder / "views.json").read_text())
    views = [FusionView(v["name"], v["width"], v["height"], np.array(v["K"]), np.array(v["cam_from_world"]),
                        Path(v["depth"]), Path(v["image"])) for v in doc["views"]]
    bounds = scene_bounds(np.array(doc["bounds"]), 0.0, 0.0)
    import open3d  # noqa: F401  (imports counted in the baseline RSS)
    import torch  # noqa: F401

    base = _rss_kb("VmRSS")
    t0 = time.perf_counter()
    out = {}
    if method == "tsdf":
        m = fuse_tsdf(views, bounds, TsdfOptions(voxel_size=voxel, max_blocks=max_blocks, uncertainty_weights=weighted), log=lambda s: None,
                      progress=False)
        out = {"blocks": m.stats["blocks"], "chunks": m.stats["chunks"], "volume_mb": m.stats["volume_mb"],
               "triangles": int(len(m.triangles))}
    else:
        r = fuse_points(views, folder / "points.ply", PointFusionOptions(), scene_diagonal=bounds.diagonal,
                        log=lambda s: None, progress=False)
        out = {"points": r.count}
    out.update(seconds=time.perf_counter() - t0, base_rss_mb=base / 1024, peak_rss_mb=_rss_kb("VmHWM") / 1024)
    print(json.dumps(out))


def _prepare(folder: Path, n: int, width: int, height: int) -> float:
    import numpy as np
    import open3d as o3d

    from murre.scene.synthetic import SyntheticSceneConfig, generate_scene

    t0 = time.perf_counter()
    syn = generate_scene(folder / "scene", SyntheticSceneConfig(seed=11, kind="room", num_views=n, width=width,
                                                                height=height, camera_jitter=0.02))
    views = []
    for v in syn.views:
        views.append({"name": v.name, "width": v.width, "height": v.height, "K": v.K.tolist(),
                      "cam_from_world": v.cam_from_world.tolist(), "depth": str(syn.depth_path(v.name)),
                      "image": str(syn.image_path(v.name))})
    V = np.asarray(o3d.io.read_triangle_mesh(str(syn.mesh_path)).vertices)
    bounds = [V.min(0).tolist(), V.max(0).tolist()]
    (folder / "views.json").write_text(json.dumps({"views": views, "bounds": bounds}))
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, nargs="+", default=[20, 200])
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--voxel", type=float, default=0.02, help="TSDF voxel (metres; the room is ~5 m)")
    ap.add_argument("--max-blocks", type=int, default=None, help="also run the chunked TSDF with this chunk size")
    ap.add_argument("--methods", nargs="+", default=["tsdf", "points"], choices=["tsdf", "points"])
    ap.add_argument("--native", action="store_true", help="TSDF without per-pixel weights (Open3D's integration)")
    ap.add_argument("--keep", type=Path, help="render into this folder (kept) instead of a temporary one")
    ap.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--method", default="tsdf", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        _worker(a.worker, a.method, a.voxel, a.max_blocks, not a.native)
        return 0

    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_fusion_") as tmp:
        for n in a.views:
            folder = (a.keep or Path(tmp)) / f"views_{n}"
            folder.mkdir(parents=True, exist_ok=True)
            if not (folder / "views.json").is_file():
                print(f"rendering {n} views at {a.width}x{a.height} ...", flush=True)
                _prepare(folder, n, a.width, a.height)
            runs = [(m, None) for m in a.methods] + ([("tsdf", a.max_blocks)] if a.max_blocks and "tsdf" in a.methods else [])
            for method, mb in runs:
                cmd = [sys.executable, __file__, "--worker", str(folder), "--method", method, "--voxel", str(a.voxel)]
                if a.native:
                    cmd.append("--native")
                if mb:
                    cmd += ["--max-blocks", str(mb)]
                r = subprocess.run(cmd, capture_output=True, text=True)
                if r.returncode != 0:
                    print(r.stderr[-3000:], file=sys.stderr)
                    return 1
                res = json.loads(r.stdout.strip().splitlines()[-1])
                label = method + (" native" if a.native and method == "tsdf" else "") + (f" (chunks of {mb} blocks)" if mb else "")
                rows.append((n, label, res))
                print(f"{n:>5} views  {label:<28} peak RSS {res['peak_rss_mb']:7.0f} MB  (after imports "
                      f"{res['base_rss_mb']:5.0f} MB)  {res['seconds']:6.1f} s  "
                      + ("  ".join(f"{k} {v}" for k, v in res.items() if k in ("blocks", "chunks", "points"))),
                      flush=True)
    print("\n| views | fusion | peak RSS (MB) | RSS after imports (MB) | volume (MB) | time (s) |")
    print("|---|---|---|---|---|---|")
    for n, label, res in rows:
        vol = f"{res['volume_mb']:.0f}" if "volume_mb" in res else "-"
        print(f"| {n} | {label} | {res['peak_rss_mb']:.0f} | {res['base_rss_mb']:.0f} | {vol} | {res['seconds']:.1f} |")
    return 0


if __name__ == "__main__":
    from murre.core.cli import run_main

    run_main(main, "rerun the benchmark")
