"""Benchmarks of whole runs and of the stages' scaling (``scripts/bench_reconstruct.py``,
``scripts/bench_depth_scaling.py`` parse the arguments and print what these return).

* :func:`bench_reconstruct`: time and peak memory of whole reconstructions (``scripts/reconstruct.py`` in fresh
  processes), two settings side by side, repeats interleaved so that load from other jobs affects both alike.
  ``caps`` compares the defaults (``depth.max_resolution`` / ``fusion.max_resolution`` 2048, points merged per
  TSDF voxel) with :data:`UNCAPPED` (the behaviour before the caps) on a scene with one 8000x6000 image among
  320x240 ones and a scene of 12 views at 3072x2304; ``deterministic`` the demo scene (unknown poses) with the
  default threads and with ``deterministic=true``.
* :func:`bench_depth` / :func:`bench_fusion`: views per second of the depth stage with 1 and 2 processes on the
  CPU (a tiny Murre checkpoint; 2 under ``accelerate launch``, gloo), every run's depth files checked identical
  to the first's, and of the fusion of many views (TSDF with per-pixel uncertainty weights, Open3D's native
  integration, the point fusion).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from murre.depth.conditioning import ConditioningConfig
from murre.depth.distributed import view_group
from murre.depth.options import DepthOptions, ModelOptions
from murre.depth.stage import depth_job, run_share, run_views
from murre.fusion import (
    FusionView,
    PointFusionOptions,
    TsdfOptions,
    fuse_points,
    fuse_tsdf,
    scene_bounds,
)
from murre.reconstruct.config import load_config
from murre.reconstruct.run import reconstruct
from murre.scene import KnownView, views_from_reconstruction, write_known_model
from murre.scene.synthetic import SyntheticSceneConfig, generate_scene
from murre.sfm import load_sfm

__all__ = ["UNCAPPED", "RECONSTRUCT_CASES", "make_scene", "run_once", "bench_reconstruct", "reconstruct_table",
           "depth_worker", "bench_depth", "bench_fusion", "scaling_table", "temporary_root"]

REPO = Path(__file__).resolve().parents[2]
RECONSTRUCT_SCRIPT = REPO / "scripts" / "reconstruct.py"
UNCAPPED = ["depth.max_resolution=0", "fusion.max_resolution=0", "fusion.points.keep_all=true"]
RECONSTRUCT_CASES = ("caps", "deterministic")
SCENE_MODES = ("mixed", "large")


# ------------------------------------------------------------------------------------------ whole runs
def make_scene(out: Path, mode: str) -> Path:
    """12 synthetic views at 320x240 with known cameras; ``mixed``: view 5 upscaled to 8000x6000;
    ``large``: every view upscaled to 3072x2304 (about 7 MP, like Strecha's 6 MP fountain-P11)."""
    import cv2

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


# runs its arguments and prints the peak RSS (bytes) of that child: the children's peak of a fresh process
_PEAK = ("import subprocess, sys; from murre.core.memory import peak_rss_bytes; r = subprocess.run(sys.argv[1:]); "
         "print('PEAK_BYTES', peak_rss_bytes(children=True), file=sys.stderr); sys.exit(r.returncode)")


def run_once(scene: Path, work: Path, overrides: Sequence[str]) -> dict:
    """One ``scripts/reconstruct.py`` run in a fresh process (``work`` emptied first): wall time, peak RSS of the
    process tree, per-stage seconds, the depth folder's and points.ply's sizes, the points."""
    if work.exists():
        shutil.rmtree(work)
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", _PEAK, sys.executable, str(RECONSTRUCT_SCRIPT), str(scene),
                        f"work_dir={work}", "progress=false", "report.enabled=false", "evaluation.enabled=false",
                        *overrides], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"reconstruct failed ({r.returncode}): {r.stderr[-2000:]}")
    peak = int(r.stderr.rsplit("PEAK_BYTES", 1)[1].split()[0])
    state = json.loads((work / "run.json").read_text())
    stages = {k: v.get("seconds", 0.0) for k, v in state["stages"].items()}
    depth_mb = sum(p.stat().st_size for p in (work / "depth").rglob("*") if p.is_file()) / 2 ** 20
    pts = state.get("summary", {}).get("fusion", {}).get("points", {})
    return {"wall": wall, "peak_mb": peak / 2 ** 20, "stages": stages,
            "depth_mb": depth_mb, "points": pts.get("points"),
            "points_mb": (work / "points.ply").stat().st_size / 2 ** 20 if (work / "points.ply").exists() else 0.0}


def bench_reconstruct(case: str, root: Path, repeats: int = 1, scenes: Sequence[str] = SCENE_MODES,
                      log: Callable[[str], None] = print) -> dict[tuple[str, str], list[dict]]:
    """``case`` (``caps`` | ``deterministic``) in ``root`` (scenes built there unless present), ``repeats`` times
    interleaved: ``{(scene, setting): [run_once results]}``."""
    if case == "caps":
        cases = [(mode, label, ov) for mode in scenes
                 for label, ov in (("capped (default)", []), ("uncapped", UNCAPPED))]
    elif case == "deterministic":
        cases = [("demo", label, ov) for label, ov in (("default threads", []), ("deterministic=true", ["deterministic=true"]))]
    else:
        raise ValueError(f"unknown case {case!r} (use {', '.join(RECONSTRUCT_CASES)})")
    built = {}
    for mode in dict.fromkeys(c[0] for c in cases):
        scene = root / mode
        if not (scene / "images").is_dir():
            log(f"building the {mode} scene in {scene} ...")
            if mode == "demo":
                generate_scene(scene, SyntheticSceneConfig(seed=0, kind="object", num_views=12, width=320, height=240))
            else:
                make_scene(scene, mode)
        built[mode] = scene
    results: dict = {c[:2]: [] for c in cases}
    for _ in range(repeats):
        for mode, label, ov in cases:  # interleaved: each repeat runs every setting once
            res = run_once(built[mode], root / f"work_{mode}", ov + (["fusion=coarse"] if mode == "demo" else []))
            results[(mode, label)].append(res)
            log(f"  {mode:<6} {label:<20} {res['wall']:7.1f} s  {json.dumps({k: round(v, 1) for k, v in res['stages'].items()})}")
    return results


def reconstruct_table(results: dict[tuple[str, str], list[dict]]) -> list[str]:
    """The markdown table of :func:`bench_reconstruct`'s results (medians of the repeats)."""
    lines = ["| scene | setting | wall (s) | sfm | depth | fusion | peak RSS (MB) | depth files (MB) | points | points.ply (MB) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for (mode, label), rs in results.items():
        st = {k: statistics.median([r["stages"].get(k, 0.0) for r in rs]) for k in ("sfm", "depth", "fusion")}
        lines.append(f"| {mode} | {label} | {statistics.median([r['wall'] for r in rs]):.1f} | {st['sfm']:.1f} | {st['depth']:.1f} | "
                     f"{st['fusion']:.1f} | {statistics.median([r['peak_mb'] for r in rs]):.0f} | {statistics.median([r['depth_mb'] for r in rs]):.1f} | "
                     f"{rs[-1]['points']} | {statistics.median([r['points_mb'] for r in rs]):.1f} |")
    return lines


# ------------------------------------------------------------------------------------------ depth scaling
def depth_worker(scene: Path, out: Path) -> None:
    """Recompute the depth stage of ``scene`` (as reconstruct's depth stage does), timed between barriers; rank 0
    (or the only process) writes ``{"seconds", "views", "processes"}`` to ``out``."""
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


_WORKER = ("import sys\nfrom pathlib import Path\n\nfrom murre.reconstruct.bench import depth_worker\n\n"
           "depth_worker(Path(sys.argv[1]), Path(sys.argv[2]))\n")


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


def bench_depth(root: Path, n_views: int, repeats: int, log: Callable[[str], None] = print) -> list[tuple]:
    """The depth stage of a synthetic ``n_views`` object scene (224x168, known cameras, SfM once) recomputed by one
    process without a launcher and by 2 under ``accelerate launch``, interleaved ``repeats`` times, each a fresh
    ``python``: rows ``(name, views, stage s, views/s, wall s, views/s of the wall)``, medians.  RuntimeError when
    a run fails or its depth files differ from the first run's."""
    from murre.depth.model.tiny import save_tiny_release  # lazy: diffusers, torch

    scene = root / "scene"
    log(f"synthetic scene: {n_views} views at 224x168, SfM with the known cameras ...")
    generate_scene(scene, SyntheticSceneConfig(seed=2, kind="object", num_views=n_views, width=224, height=168,
                                               write_known_cameras=True))
    ckpt = save_tiny_release(root / "tiny", default_denoising_steps=1, default_ensemble_size=2)
    model = ["model.processing_resolution=64", "model.dtype=fp32", "model.device=cpu", "model.views_per_batch=1"]
    reconstruct(scene, load_config(["progress=false", "report.enabled=false", "evaluation.enabled=false",
                                    "fusion=coarse", "fusion.method=points", f"model.checkpoint={ckpt}", *model]),
                log=lambda s: None)
    sfm = load_sfm(scene / "murre")
    views = views_from_reconstruction(sfm.reconstruction)
    meta = json.loads(next((scene / "murre" / "depth").glob("*.json")).read_text())
    model_options = ModelOptions(checkpoint=str(ckpt), processing_resolution=64, dtype="fp32", device="cpu",
                                 views_per_batch=1)
    job = depth_job(scene / "murre", sfm.image_dir, views, "murre", meta["settings"]["fingerprint"], DepthOptions(),
                    model_options, ConditioningConfig(), progress=False)
    (scene / "bench_job.json").write_text(json.dumps({"job": job, "names": [v.name for v in views]}))
    worker = root / "depth_worker.py"
    worker.write_text(_WORKER)
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    cmds = {
        1: [sys.executable, str(worker), str(scene)],
        2: [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", "2",
            "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port", "PORT",
            str(worker), str(scene)],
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
                raise RuntimeError(f"{' '.join(cmd[:4])} ... failed:\n{p.stderr[-3000:]}")
            d = json.loads(out.read_text())
            dig = _digest(scene / "murre" / "depth")
            ref = ref or dig
            if dig != ref:
                raise RuntimeError("depth files differ between runs")
            res[nproc].append((d["seconds"], wall))
            log(f"  repeat {r + 1}: {nproc} process(es): stage {d['seconds']:.2f} s, wall {wall:.2f} s")
    rows = []
    for nproc, vals in res.items():
        st = statistics.median(v[0] for v in vals)
        wall = statistics.median(v[1] for v in vals)
        rows.append((f"depth, {nproc} process(es)" + (" (accelerate launch)" if nproc > 1 else ""), len(views),
                     st, len(views) / st, wall, len(views) / wall))
    return rows


def bench_fusion(root: Path, n_views: int, repeats: int, width: int = 320, height: int = 240,
                 voxel: float = 0.02, log: Callable[[str], None] = print) -> list[tuple]:
    """Fusion of ``n_views`` synthetic room views as reconstruct runs it: the TSDF with per-pixel weights from
    an uncertainty map beside each depth map (the default), Open3D's own integration (``uncertainty_weights=
    false``) and the point fusion, each in this process, interleaved ``repeats`` times: rows as
    :func:`bench_depth`'s (no wall columns)."""
    import open3d as o3d

    log(f"synthetic room: {n_views} views at {width}x{height} ...")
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
            lambda: fuse_points(views, root / "points.ply", PointFusionOptions(), bounds=bounds, **quiet),
    }
    times: dict[str, list[float]] = {k: [] for k in runs}
    sizes: dict[str, int] = {}
    for r in range(repeats):
        for k, fn in runs.items():
            t0 = time.perf_counter()
            res = fn()
            times[k].append(time.perf_counter() - t0)
            sizes[k] = _fusion_size(res)
            log(f"  repeat {r + 1}: {k}: {times[k][-1]:.1f} s ({sizes[k]} {'points' if 'point' in k else 'vertices'})")
    return [(k, n_views, statistics.median(v), n_views / statistics.median(v), None, None) for k, v in times.items()]


def _fusion_size(res) -> int:
    """Vertices of a fused mesh or points of the fused cloud (a check that the fusion produced geometry)."""
    return int(res.count) if hasattr(res, "count") else int(len(res.vertices))


def scaling_table(rows: Sequence[tuple]) -> list[str]:
    """The markdown table of :func:`bench_depth` / :func:`bench_fusion` rows."""
    lines = ["| stage | views | stage time (s) | views / s | wall incl. start-up (s) | views / s (wall) |",
             "|---|---|---|---|---|---|"]
    for name, n, st, vps, wall, vpw in rows:
        w = f"{wall:.1f}" if wall is not None else "-"
        vw = f"{vpw:.2f}" if vpw is not None else "-"
        lines.append(f"| {name} | {n} | {st:.2f} | {vps:.2f} | {w} | {vw} |")
    return lines


def temporary_root(prefix: str, keep: Path | None = None) -> Path:
    """``keep`` (created) or a new temporary folder."""
    root = Path(keep or tempfile.mkdtemp(prefix=prefix))
    root.mkdir(parents=True, exist_ok=True)
    return root
