"""Fusion benchmarks (``scripts/bench_fusion.py`` parses the arguments and calls these).

Two benchmarks, each printing beside a stage's time its work and rate:

* :func:`rss_benchmark`: peak memory (RSS) and time of the TSDF and the point fusion against the number of
  views (a synthetic room rendered at each count, each fusion in a fresh process): streaming means the
  volume, not the views.
* :func:`fusion_work_dir_benchmark`: the fusions of a reconstruction's work folder (read as its fusion stage
  reads it, :func:`murre.fusion.work.fuse_work_dir`), with :func:`fuse_once` and :func:`chamfer`.

Work: the TSDF integrates every pixel with depth into the voxels of its blocks; the point fusion checks
pixels against up to ``num_neighbors`` neighbours each (``checked`` pixels x neighbours = the checks).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np

from murre.core.bench import machine_line, rate, si
from murre.core.memory import peak_rss_bytes, rss_bytes
from murre.fusion.ply import read_points_ply
from murre.fusion.points import PointFusionOptions, VoxelMerge, fuse_points
from murre.fusion.tsdf import TsdfOptions, fuse_tsdf
from murre.fusion.views import FusionView, scene_bounds
from murre.fusion.work import FusionOptions, point_neighbors, point_voxel, work_dir_views
from murre.scene.synthetic import SyntheticSceneConfig, generate_scene

__all__ = ["prepare_room", "room_views", "fuse_once", "rss_worker", "rss_benchmark", "chamfer", "fusion_work_dir_inputs",
           "fusion_work_dir_benchmark", "FUSION_WORK_DIR_COLUMNS"]


def prepare_room(folder: Path, n: int, width: int, height: int, seed: int = 11) -> float:
    """Render ``n`` views of one synthetic room into ``folder`` (exact depth) and list them in views.json;
    returns the seconds it took."""
    import open3d as o3d


    t0 = time.perf_counter()
    syn = generate_scene(folder / "scene", SyntheticSceneConfig(seed=seed, kind="room", num_views=n, width=width,
                                                                height=height, camera_jitter=0.02))
    views = [{"name": v.name, "width": v.width, "height": v.height, "K": v.K.tolist(),
              "cam_from_world": v.cam_from_world.tolist(), "depth": str(syn.depth_path(v.name)),
              "image": str(syn.image_path(v.name))} for v in syn.views]
    V = np.asarray(o3d.io.read_triangle_mesh(str(syn.mesh_path)).vertices)
    (folder / "views.json").write_text(json.dumps({"views": views, "bounds": [V.min(0).tolist(), V.max(0).tolist()]}))
    return time.perf_counter() - t0


def room_views(folder: Path):
    """(views, bounds) of a folder written by :func:`prepare_room`."""

    doc = json.loads((folder / "views.json").read_text())
    views = [FusionView(v["name"], v["width"], v["height"], np.array(v["K"]), np.array(v["cam_from_world"]),
                        Path(v["depth"]), Path(v["image"])) for v in doc["views"]]
    return views, scene_bounds(np.array(doc["bounds"]), 0.0, 0.0)


def depth_pixels(views) -> int:
    """Pixels with depth over the views (what the TSDF integrates)."""
    return int(sum(np.count_nonzero(v.load_depth()) for v in views))


def fuse_once(method: str, views, bounds, out_dir: Path, voxel: float | None = None, tsdf_options=None,
              point_options=None, neighbors=None) -> dict:
    """One fusion; returns its seconds, work and output sizes.  ``method``: ``tsdf``, ``points`` (at the
    output voxel ``voxel``) or ``points_full`` (``keep_all``: every pixel checked, every consistent one kept)."""

    quiet = dict(log=lambda s: None, progress=False)
    t0 = time.perf_counter()
    if method == "tsdf":
        opt = tsdf_options or TsdfOptions(voxel_size=voxel)
        m = fuse_tsdf(views, bounds, opt, **quiet)
        s = m.stats
        return {"seconds": time.perf_counter() - t0, "blocks": s["blocks"], "chunks": s["chunks"],
                "volume_mb": s["volume_mb"], "voxels": s["blocks"] * opt.block_resolution ** 3,
                "triangles": int(len(m.triangles)), "output": f"{len(m.triangles)} triangles"}
    if method not in ("points", "points_full"):
        raise ValueError(f"fusion method must be tsdf, points or points_full, got {method!r}")
    opt = replace(point_options or PointFusionOptions(), keep_all=method == "points_full")
    path = out_dir / f"{method}.ply"
    r = fuse_points(views, path, opt, neighbors=neighbors, bounds=bounds,
                    voxel_size=None if opt.keep_all else voxel, **quiet)
    s = r.stats
    return {"seconds": time.perf_counter() - t0, "pixels": s["pixels"], "checked": s["checked"],
            "checks": s["checked"] * opt.num_neighbors, "consistent": s["consistent"], "points": r.count,
            "path": str(path), "output": f"{r.count} points"}


def rss_worker(folder: Path, method: str, voxel: float, max_blocks: int | None, weighted: bool = True) -> dict:
    """One fusion of a :func:`prepare_room` folder in this (fresh) process: time, work, RSS after the
    imports and peak RSS (VmHWM)."""
    import open3d  # noqa: F401  (imports counted in the baseline RSS)
    import torch  # noqa: F401

    views, bounds = room_views(folder)
    base = rss_bytes()
    out = fuse_once(method, views, bounds, folder, voxel=voxel,
                    tsdf_options=TsdfOptions(voxel_size=voxel, max_blocks=max_blocks, uncertainty_weights=weighted))
    out.update(base_rss_mb=base / 2 ** 20, peak_rss_mb=peak_rss_bytes() / 2 ** 20, pixels_in=depth_pixels(views))
    return out


def result_row(label: str, res: dict, pixels_in: int) -> dict:
    """A table row: time, input pixels, the stage's own work and its rate."""
    s = res["seconds"]
    row = {"fusion": label, "s": s, "input px": si(pixels_in), "input px/s": si(rate(pixels_in, s))}
    if "checked" in res:
        row.update({"work": f"{si(res['checked'])}px checked", "work/s": si(rate(res["checked"], s), "px/s"),
                    "checks/s": si(rate(res["checks"], s))})
    else:
        row.update({"work": f"{si(res['voxels'])} voxels", "work/s": si(rate(pixels_in, s), "px/s")})
    row["output"] = res.get("output")
    return row


def rss_benchmark(view_counts, width: int, height: int, voxel: float, methods, max_blocks: int | None = None,
                  native: bool = False, keep: Path | None = None, script: Path | None = None,
                  say: Callable[[str], None] = print) -> list[dict]:
    """Peak RSS and time of each fusion method against the number of views (each in a fresh process
    running ``script --worker``); prints a line per run and returns the table rows."""

    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_fusion_") as tmp:
        for n in view_counts:
            folder = (keep or Path(tmp)) / f"views_{n}"
            folder.mkdir(parents=True, exist_ok=True)
            if not (folder / "views.json").is_file():
                say(f"rendering {n} views at {width}x{height} ...")
                prepare_room(folder, n, width, height)
            runs = [(m, None) for m in methods] + ([("tsdf", max_blocks)] if max_blocks and "tsdf" in methods else [])
            for method, mb in runs:
                cmd = [sys.executable, str(script), "--worker", str(folder), "--method", method, "--voxel", str(voxel)]
                if native:
                    cmd.append("--native")
                if mb:
                    cmd += ["--max-blocks", str(mb)]
                r = subprocess.run(cmd, capture_output=True, text=True)
                if r.returncode != 0:
                    raise RuntimeError(f"fusion worker failed ({method}, {n} views): {r.stderr[-3000:]}")
                res = json.loads(r.stdout.strip().splitlines()[-1])
                label = method + (" native" if native and method == "tsdf" else "") + (f" (chunks of {mb} blocks)" if mb else "")
                row = {"views": n, **result_row(label, res, res["pixels_in"]), "peak RSS MB": res["peak_rss_mb"],
                       "RSS after imports MB": res["base_rss_mb"], "volume MB": res.get("volume_mb")}
                rows.append(row)
                say(f"{n:>5} views  {label:<28} peak RSS {res['peak_rss_mb']:7.0f} MB  {res['seconds']:6.2f} s  "
                    f"{row['work']} at {row['work/s']}  -> {res['output']}")
    return rows


RSS_COLUMNS = ["views", "fusion", "peak RSS MB", "RSS after imports MB", "volume MB", "s", "input px", "work",
               "work/s", "output"]


def chamfer(A: np.ndarray, B: np.ndarray) -> tuple[float, float, float]:
    """(Chamfer distance, mean A -> B, mean B -> A): the Chamfer distance is the mean of the two mean
    nearest-neighbour distances."""
    from scipy.spatial import cKDTree

    ab = float(cKDTree(B).query(A)[0].mean())
    ba = float(cKDTree(A).query(B)[0].mean())
    return 0.5 * (ab + ba), ab, ba


# ------------------------------------------------------------------------------ fusion of a work folder
def fusion_work_dir_inputs(work_dir: Path, fusion_options=None):
    """(views, bounds, neighbours, voxel, options) of a reconstruction's work folder, as its fusion stage
    sees them (:func:`murre.fusion.work.fuse_work_dir`)."""
    fo = fusion_options or FusionOptions()
    fo.validate()
    views, bounds = work_dir_views(work_dir, fo, log=lambda s: None)
    return views, bounds, point_neighbors(work_dir, views, fo), point_voxel(views, bounds, fo), fo


def _merged_full_cloud(path: Path, voxel: float) -> np.ndarray:
    """The full-resolution cloud (every consistent pixel) merged per voxel: the default output before the
    output-resolution check."""
    P, C = read_points_ply(path)
    m = VoxelMerge(voxel)
    m.add(P, C if C is not None else np.zeros_like(P))
    return m.result()[0]


def fusion_work_dir_benchmark(work_dir: Path, out_dir: Path, methods=("tsdf", "points", "points_full"), repeats: int = 1,
                       threads: int | None = None, say: Callable[[str], None] = print) -> tuple[list[dict], dict]:
    """The fusions of a work folder, interleaved ``repeats`` times (median time); returns the rows and the
    comparison of the output-resolution cloud with the full-resolution one (when both ran).  ``threads``:
    the point fusion's (``points.threads``; the TSDF's are Open3D's, ``OMP_NUM_THREADS``)."""
    views, bounds, nb, voxel, fo = fusion_work_dir_inputs(work_dir)
    if threads is not None:
        fo.points.threads = int(threads)
    pixels_in = depth_pixels(views)
    w, h = views[0].capped_size() or views[0].depth_size
    say(f"{work_dir}: {len(views)} views, depth {w}x{h}, {si(pixels_in)}px with depth, voxel {voxel:.4g}; "
        f"point fusion threads {fo.points.threads or 'all'}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}")
    runs: dict[str, list[dict]] = {m: [] for m in methods}
    for r in range(max(1, repeats)):
        for m in methods:
            res = fuse_once(m, views, bounds, out_dir, voxel=voxel, tsdf_options=fo.tsdf, point_options=fo.points,
                            neighbors=nb)
            runs[m].append(res)
            say(f"  round {r + 1}: {m} {res['seconds']:.2f} s -> {res['output']}  ({machine_line()})")
    labels = {"tsdf": "tsdf", "points": "points (output resolution)", "points_full": "points keep_all (every pixel)"}
    rows = []
    for m in methods:
        med = sorted(runs[m], key=lambda x: x["seconds"])[(len(runs[m]) - 1) // 2]  # the (lower) median run
        rows.append(result_row(labels[m], med, pixels_in))
    if "tsdf" in runs:  # per round (the runs of one round saw the same load), then the median
        for row, m in zip(rows, methods):
            per_round = sorted(a["seconds"] / b["seconds"] for a, b in zip(runs[m], runs["tsdf"]))
            row["s / tsdf"] = per_round[(len(per_round) - 1) // 2]
            row["s / tsdf per round"] = " ".join(f"{x:.2f}" for x in (a["seconds"] / b["seconds"]
                                                                        for a, b in zip(runs[m], runs["tsdf"])))
    comparison = {}
    if "points" in runs and "points_full" in runs:
        fast = read_points_ply(runs["points"][-1]["path"])[0]
        full = _merged_full_cloud(Path(runs["points_full"][-1]["path"]), voxel)
        cd, ab, ba = chamfer(fast, full)
        comparison = {"voxel": voxel, "points": len(fast), "full_points": len(full), "count_ratio": len(fast) / len(full),
                      "chamfer_voxels": cd / voxel, "fast_to_full_voxels": ab / voxel, "full_to_fast_voxels": ba / voxel,
                      "checked_fraction": runs["points"][-1]["checked"] / max(runs["points"][-1]["pixels"], 1)}
    return rows, comparison


FUSION_WORK_DIR_COLUMNS = ["fusion", "s", "s / tsdf", "s / tsdf per round", "input px", "input px/s", "work", "work/s", "checks/s", "output"]
