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
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _cpu() -> str:
    try:
        info = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    except OSError:
        return platform.processor()
    model = next((ln.split(":", 1)[1].strip() for ln in info.splitlines() if ln.startswith("Model name")), "?")
    flags = next((ln.split(":", 1)[1].split() for ln in info.splitlines() if ln.startswith("Flags")), [])
    isa = "AMX" if "amx_bf16" in flags else ("AVX-512" if "avx512f" in flags else ("AVX2" if "avx2" in flags else "-"))
    return f"{model} ({isa}; {os.cpu_count()} logical CPUs)"


# ------------------------------------------------------------------------------------------ depth worker
def _worker(scene: Path, ckpt: Path, out: Path) -> None:
    """Recompute the depth stage of ``scene`` (as reconstruct's depth stage does), timed between barriers."""
    from murre.depth.distributed import view_group
    from murre.depth.stage import run_share, run_views

    doc = json.loads((scene / "bench_job.json").read_text())
    job, names = doc["job"], doc["names"]
    group = view_group()  # every view is recomputed (the stage's own finished-view check is left out)
    if group is not None:
        group.barrier()
    t0 = time.perf_counter()
    if group is None:
        run_views(job, names, log=lambda s: None)
    else:
        run_share(group, job, names, lambda s: None)
    dt = time.perf_counter() - t0
    if group is None or group.is_main:
        out.write_text(json.dumps({"seconds": dt, "views": len(names), "processes": 1 if group is None else group.world}))


def _digest(depth_dir: Path) -> str:
    h = hashlib.sha1()
    for p in sorted(depth_dir.glob("*.npy")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def _port() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return str(s.getsockname()[1])


def bench_depth(root: Path, n_views: int, repeats: int) -> list[tuple]:
    from murre.depth.model.tiny import save_tiny_release
    from murre.reconstruct import load_config, reconstruct
    from murre.scene.synthetic import SyntheticSceneConfig, generate_scene

    scene = root / "scene"
    print(f"synthetic scene: {n_views} views at 224x168, SfM with the known cameras ...", flush=True)
    generate_scene(scene, SyntheticSceneConfig(seed=2, kind="object", num_views=n_views, width=224, height=168,
                                               write_known_cameras=True))
    ckpt = save_tiny_release(root / "tiny", default_denoising_steps=1, default_ensemble_size=2)
    model = ["model.processing_resolution=64", "model.dtype=fp32", "model.device=cpu", "model.views_per_batch=1"]
    reconstruct(scene, load_config(["progress=false", "report.enabled=false", "evaluation.enabled=false",
                                    "fusion=coarse", "fusion.method=points", f"model.checkpoint={ckpt}", *model]),
                log=lambda s: None)
    from murre.scene import views_from_reconstruction
    from murre.sfm import load_sfm

    sfm = load_sfm(scene / "murre")
    views = views_from_reconstruction(sfm.reconstruction)
    meta = json.loads(next((scene / "murre" / "depth").glob("*.json")).read_text())
    job = {"work_dir": str(scene / "murre"), "image_dir": str(sfm.image_dir), "source": "murre",
           "fingerprint": meta["settings"]["fingerprint"], "min_points": 10, "progress": False,
           "sizes": {v.name: [v.width, v.height] for v in views}, "baseline": {},
           "model": {"checkpoint": str(ckpt), "processing_resolution": 64, "dtype": "fp32", "device": "cpu",
                     "views_per_batch": 1},
           "conditioning": {"knn_k": None, "use_distance": None, "keep_near_outliers": None}}
    (scene / "bench_job.json").write_text(json.dumps({"job": job, "names": [v.name for v in views]}))
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    cmds = {
        1: [sys.executable, __file__, "--worker", str(scene), str(ckpt)],
        2: [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", "2",
            "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port", "PORT",
            __file__, "--worker", str(scene), str(ckpt)],
    }
    res: dict[int, list[tuple[float, float]]] = {1: [], 2: []}
    ref = None
    for r in range(repeats):
        for nproc, cmd in cmds.items():
            out = root / f"res_{nproc}.json"
            out.unlink(missing_ok=True)
            cmd = [c if c != "PORT" else _port() for c in cmd] + [str(out)]
            t0 = time.perf_counter()
            p = subprocess.run(cmd, capture_output=True, text=True, env=env)
            wall = time.perf_counter() - t0
            if p.returncode != 0:
                raise SystemExit(f"error: {' '.join(cmd[:4])} ... failed:\n{p.stderr[-3000:]}")
            d = json.loads(out.read_text())
            dig = _digest(scene / "murre" / "depth")
            ref = ref or dig
            if dig != ref:
                raise SystemExit("error: depth files differ between runs")
            res[nproc].append((d["seconds"], wall))
            print(f"  repeat {r + 1}: {nproc} process(es): stage {d['seconds']:.2f} s, wall {wall:.2f} s", flush=True)
    rows = []
    for nproc, vals in res.items():
        st = statistics.median(v[0] for v in vals)
        wall = statistics.median(v[1] for v in vals)
        rows.append((f"depth, {nproc} process(es)" + (" (accelerate launch)" if nproc > 1 else ""), len(views),
                     st, len(views) / st, wall, len(views) / wall))
    return rows


def bench_fusion(root: Path, n_views: int, repeats: int, width: int = 320, height: int = 240,
                 voxel: float = 0.02) -> list[tuple]:
    """Fusion of ``n_views`` synthetic room views as reconstruct runs it: the TSDF with per-pixel weights from
    an uncertainty map beside each depth map (the default), Open3D's own integration (``uncertainty_weights=
    false``) and the point fusion, interleaved ``repeats`` times."""
    import numpy as np
    import open3d as o3d

    from murre.fusion import FusionView, PointFusionOptions, TsdfOptions, fuse_points, fuse_tsdf, scene_bounds
    from murre.scene.synthetic import SyntheticSceneConfig, generate_scene

    print(f"synthetic room: {n_views} views at {width}x{height} ...", flush=True)
    syn = generate_scene(root / "room", SyntheticSceneConfig(seed=11, kind="room", num_views=n_views, width=width,
                                                             height=height, camera_jitter=0.02))
    rng = np.random.default_rng(0)
    views = []
    for v in syn.views:
        # an uncertainty map like the depth stage's (per pixel, in scene units, growing with depth): the TSDF
        # turns it into the per-pixel weights 1 / (1 + (u / (0.5 x truncation))^2)
        d = np.load(syn.depth_path(v.name))
        u_path = root / "room_uncertainty" / f"{v.name}.uncertainty.npy"
        u_path.parent.mkdir(parents=True, exist_ok=True)
        np.save(u_path, (0.01 * d * (1.0 + rng.random(d.shape))).astype(np.float32))
        views.append(FusionView(v.name, v.width, v.height, v.K, v.cam_from_world, syn.depth_path(v.name),
                                syn.image_path(v.name), uncertainty_path=u_path))
    V = np.asarray(o3d.io.read_triangle_mesh(str(syn.mesh_path)).vertices)
    bounds = scene_bounds(np.array([V.min(0), V.max(0)]), 0.0, 0.0)
    quiet = dict(log=lambda s: None, progress=False)
    runs = {
        "fusion, TSDF (per-pixel uncertainty weights, default)":
            lambda: fuse_tsdf(views, bounds, TsdfOptions(voxel_size=voxel), **quiet),
        "fusion, TSDF (Open3D native integration)":
            lambda: fuse_tsdf(views, bounds, TsdfOptions(voxel_size=voxel, uncertainty_weights=False), **quiet),
        "fusion, point cloud":
            lambda: fuse_points(views, root / "points.ply", PointFusionOptions(), scene_diagonal=bounds.diagonal, **quiet),
    }
    times: dict[str, list[float]] = {k: [] for k in runs}
    sizes: dict[str, int] = {}
    for r in range(repeats):
        for k, fn in runs.items():
            t0 = time.perf_counter()
            res = fn()
            times[k].append(time.perf_counter() - t0)
            sizes[k] = _fusion_size(res)
            print(f"  repeat {r + 1}: {k}: {times[k][-1]:.1f} s ({sizes[k]} {'points' if 'point' in k else 'vertices'})",
                  flush=True)
    return [(k, n_views, statistics.median(v), n_views / statistics.median(v), None, None) for k, v in times.items()]


def _fusion_size(res) -> int:
    """Vertices of a fused mesh or points of the fused cloud (a check that the fusion produced geometry)."""
    return int(res.count) if hasattr(res, "count") else int(len(res.vertices))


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
    ap.add_argument("--worker", nargs=3, type=Path, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        _worker(*a.worker)
        return 0
    rows = []
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="bench_depth_scaling_") as tmp:
        if not a.skip_depth:
            rows += bench_depth(Path(tmp), a.views, a.repeats)
        if not a.skip_fusion:
            w, h = (int(x) for x in a.fusion_size.lower().split("x"))
            rows += bench_fusion(Path(tmp), a.fusion_views, a.fusion_repeats, w, h, a.fusion_voxel)
    print(f"\nCPU: {_cpu()}; OMP_NUM_THREADS=1 per depth process; tiny Murre checkpoint (1 step, ensemble 2, "
          f"processing resolution 64, fp32); fusion views {a.fusion_size}, TSDF voxel {a.fusion_voxel:g}; medians of "
          f"{a.repeats} (depth) / {a.fusion_repeats} (fusion) run(s); load average (1/5/15 min) "
          f"{'/'.join(f'{x:.1f}' for x in load0)} at the start, {'/'.join(f'{x:.1f}' for x in os.getloadavg())} at the end\n")
    print("| stage | views | stage time (s) | views / s | wall incl. start-up (s) | views / s (wall) |")
    print("|---|---|---|---|---|---|")
    for name, n, st, vps, wall, vpw in rows:
        w = f"{wall:.1f}" if wall is not None else "-"
        vw = f"{vpw:.2f}" if vpw is not None else "-"
        print(f"| {name} | {n} | {st:.2f} | {vps:.2f} | {w} | {vw} |")
    return 0


if __name__ == "__main__":
    from murre.core.cli import run_main

    run_main(main, "rerun the benchmark")
