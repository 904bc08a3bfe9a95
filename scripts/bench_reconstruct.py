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
Each line is the median of ``--repeats`` runs.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

UNCAPPED = ["depth.max_resolution=0", "fusion.max_resolution=0", "fusion.points.keep_all=true"]


def make_scene(out: Path, mode: str) -> Path:
    """12 synthetic views at 320x240 with known cameras; ``mixed``: view 5 upscaled to 8000x6000;
    ``large``: every view upscaled to 3072x2304 (about 7 MP, like Strecha's 6 MP fountain-P11)."""
    import cv2
    import numpy as np

    from murre.scene import KnownView, write_known_model
    from murre.scene.synthetic import SyntheticSceneConfig, generate_scene

    syn = generate_scene(out, SyntheticSceneConfig(seed=0, kind="object", num_views=12, width=320, height=240))
    views = []
    for i, v in enumerate(syn.views):
        K, w, h = v.K.copy(), v.width, v.height
        if (mode == "mixed" and i == 5) or mode == "large":
            W, H = (8000, 6000) if mode == "mixed" else (3072, 2304)
            img = cv2.resize(cv2.imread(str(out / "images" / v.name)), (W, H), interpolation=cv2.INTER_CUBIC)
            noise = np.random.default_rng(i).normal(0, 2, img.shape)  # some texture for SIFT at full size
            cv2.imwrite(str(out / "images" / v.name), np.clip(img + noise, 0, 255).astype(np.uint8))
            K[0] *= W / w
            K[1] *= H / h
            w, h = W, H
        views.append(KnownView(v.name, w, h, K, v.cam_from_world))
    write_known_model(out, views)
    return out


# runs its arguments and prints the peak RSS (KB) of that child: RUSAGE_CHILDREN of a fresh process
_PEAK = ("import resource, subprocess, sys; r = subprocess.run(sys.argv[1:]); "
         "print('PEAK_KB', resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, file=sys.stderr); "
         "sys.exit(r.returncode)")


def run_once(scene: Path, work: Path, overrides: list[str]) -> dict:
    if work.exists():
        shutil.rmtree(work)
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", _PEAK, sys.executable, str(REPO / "scripts" / "reconstruct.py"),
                        str(scene), f"work_dir={work}", "progress=false", "report.enabled=false",
                        "evaluation.enabled=false", *overrides], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"reconstruct failed ({r.returncode}): {r.stderr[-2000:]}")
    peak = int(r.stderr.rsplit("PEAK_KB", 1)[1].split()[0])
    state = json.loads((work / "run.json").read_text())
    stages = {k: v.get("seconds", 0.0) for k, v in state["stages"].items()}
    depth_mb = sum(p.stat().st_size for p in (work / "depth").rglob("*") if p.is_file()) / 2 ** 20
    pts = state.get("summary", {}).get("fusion", {}).get("points", {})
    return {"wall": wall, "peak_mb": peak / 1024, "stages": stages,
            "depth_mb": depth_mb, "points": pts.get("points"),
            "points_mb": (work / "points.ply").stat().st_size / 2 ** 20 if (work / "points.ply").exists() else 0.0}


def median(xs):
    xs = sorted(xs)
    return xs[len(xs) // 2] if len(xs) % 2 else 0.5 * (xs[len(xs) // 2 - 1] + xs[len(xs) // 2])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("case", choices=["caps", "deterministic"])
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--scenes", nargs="+", choices=["mixed", "large"], default=["mixed", "large"],
                    help="caps: which scenes (default both)")
    ap.add_argument("--keep", type=Path, help="build the scenes here (kept) instead of a temporary folder")
    a = ap.parse_args(argv)
    import platform

    cpu = platform.processor() or "?"
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                   if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    print(f"{cpu}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}; median of {a.repeats} run(s)")
    tmp = Path(a.keep or tempfile.mkdtemp(prefix="bench_reconstruct_"))
    tmp.mkdir(parents=True, exist_ok=True)
    if a.case == "caps":
        cases = [(mode, label, ov) for mode in a.scenes
                 for label, ov in (("capped (default)", []), ("uncapped", UNCAPPED))]
    else:
        cases = [("demo", label, ov) for label, ov in (("default threads", []), ("deterministic=true", ["deterministic=true"]))]
    scenes = {}
    for mode in dict.fromkeys(c[0] for c in cases):
        scene = tmp / mode
        if not (scene / "images").is_dir():
            print(f"building the {mode} scene in {scene} ...", flush=True)
            if mode == "demo":
                from murre.scene.synthetic import SyntheticSceneConfig, generate_scene

                generate_scene(scene, SyntheticSceneConfig(seed=0, kind="object", num_views=12, width=320, height=240))
            else:
                make_scene(scene, mode)
        scenes[mode] = scene
    results: dict = {c[:2]: [] for c in cases}
    for _ in range(a.repeats):
        for mode, label, ov in cases:  # interleaved: each repeat runs every setting once
            res = run_once(scenes[mode], tmp / f"work_{mode}", ov + (["fusion=coarse"] if mode == "demo" else []))
            results[(mode, label)].append(res)
            print(f"  {mode:<6} {label:<20} {res['wall']:7.1f} s  {json.dumps({k: round(v, 1) for k, v in res['stages'].items()})}",
                  flush=True)
    print()
    print("| scene | setting | wall (s) | sfm | depth | fusion | peak RSS (MB) | depth files (MB) | points | points.ply (MB) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for (mode, label), rs in results.items():
        st = {k: median([r["stages"].get(k, 0.0) for r in rs]) for k in ("sfm", "depth", "fusion")}
        print(f"| {mode} | {label} | {median([r['wall'] for r in rs]):.1f} | {st['sfm']:.1f} | {st['depth']:.1f} | "
              f"{st['fusion']:.1f} | {median([r['peak_mb'] for r in rs]):.0f} | {median([r['depth_mb'] for r in rs]):.1f} | "
              f"{rs[-1]['points']} | {median([r['points_mb'] for r in rs]):.1f} |")
    if not a.keep:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    from murre.core.cli import run_main

    run_main(main, "rerun the benchmark")
