#!/usr/bin/env python
"""SfM points against ground truth: point count, density and depth error per scene and option variant.

    python scripts/bench_sfm.py [--scenes fountain dtu24 synthetic synthetic3] [--variants NAME ...]
                                [--data ../shared/data] [--work DIR] [--repeats 1]

Scenes (the real ones are skipped when ``--data`` lacks them):
  fountain    fountain_small, 33 views, known poses; error vs the sensor depth (pairs by sorted order)
  dtu24       DTU scan24 (MonoSDF crops 384x384), views 22/25/28 with known poses; no ground truth
  synthetic   murre.scene.synthetic object scene, 8 views 320x240, exact depth
  synthetic3  murre.scene.synthetic object scene, 3 wide-baseline views 384x384 (a DTU-like sparse set)

Each variant is ``SfmOptions`` overrides (see VARIANTS; ``dense.*`` / ``loftr.*`` for the nested ones).
Per run: 3D points, observed points per view, the median / 90th percentile of the relative error of the
rasterised sparse depth against the ground truth, the share of sparse pixels more than 5 % off, the mean
reprojection error, seconds per view (all stages, no cache).  The CPU model is printed with the table;
with ``--repeats`` > 1 the variants run interleaved and the median time is reported.
"""
from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]

# name -> SfmOptions overrides.  "colmap" is the project's former default (before two-view tracks etc.); the
# "+..." variants add the known-pose choices one at a time, at COLMAP's 1.5 deg minimum triangulation angle.
_SIFT = {"min_triangulation_angle": 1.5}
VARIANTS: dict[str, dict] = {
    "colmap": {**_SIFT, "two_view_tracks": False, "guided_matching": False, "verification": "ransac",
               "max_num_features": 8192, "affine_shape": False},
    "+two_view": {**_SIFT, "two_view_tracks": True, "guided_matching": False, "verification": "ransac",
                  "max_num_features": 8192, "affine_shape": False},
    "+two_view+guided": {**_SIFT, "two_view_tracks": True, "guided_matching": True, "verification": "ransac",
                         "max_num_features": 8192, "affine_shape": False},
    "+two_view+known": {**_SIFT, "two_view_tracks": True, "guided_matching": False, "verification": "known_poses",
                        "max_num_features": 8192, "affine_shape": False},
    "+two_view+known+affine": {**_SIFT, "two_view_tracks": True, "guided_matching": False,
                               "verification": "known_poses", "max_num_features": 32768, "affine_shape": True},
    "+two_view+guided+affine": {**_SIFT, "two_view_tracks": True, "guided_matching": True, "verification": "ransac",
                                "max_num_features": 32768, "affine_shape": True},
    "sift": {},  # the current defaults (on > 5 images: +two_view+known with a 5 deg minimum angle)
    "dense": {"matcher": "dense"},
    "dense_angle1.5": {"matcher": "dense", "min_triangulation_angle": 1.5},
}


def cpu_description() -> str:
    model, flags = platform.processor() or "unknown CPU", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
            elif line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    isa = "AMX" if "amx_tile" in flags else "no AMX"
    isa += ", AVX-512" if "avx512f" in flags else (", AVX2 only" if "avx2" in flags else ", no AVX2")
    return f"{model} ({isa}), {os.cpu_count()} CPUs"


def _options(overrides: dict):
    from murre.sfm import SfmOptions
    from murre.sfm.dense import DenseOptions
    from murre.sfm.learned import LoftrOptions

    flat = {k: v for k, v in overrides.items() if "." not in k}
    dense = {k.split(".", 1)[1]: v for k, v in overrides.items() if k.startswith("dense.")}
    loftr = {k.split(".", 1)[1]: v for k, v in overrides.items() if k.startswith("loftr.")}
    return SfmOptions(**flat, dense=DenseOptions(**dense), loftr=LoftrOptions(**loftr))


def prepare_scenes(names: list[str], data: Path, work: Path) -> dict[str, tuple[Path, object]]:
    """name -> (scene folder, gt(name) -> depth or None)."""
    import cv2

    from murre.scene import write_known_model
    from murre.scene.importers import import_cameras, import_scene, populate_scene_images
    from murre.scene.synthetic import SyntheticSceneConfig, generate_scene

    out = {}
    for name in names:
        folder = work / name
        if name == "fountain":
            src = data / "fountain_small"
            if not src.is_dir():
                print(f"skipping fountain: {src} not found")
                continue
            if not (folder / "sparse").exists():
                import_scene("log", src / "key.log", folder)
            depth = dict(zip(sorted(p.name for p in (src / "image").iterdir()), sorted((src / "depth").iterdir())))
            out[name] = (folder, lambda n, d=depth: cv2.imread(str(d[n]), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000)
        elif name == "dtu24":
            src = data / "dtu_scan24_monosdf"
            if not src.is_dir():
                print(f"skipping dtu24: {src} not found")
                continue
            if not (folder / "sparse").exists():
                views = import_cameras("monosdf", src / "cameras.npz", image_dir=src, source_size=(1600, 1200))
                names_sorted = sorted(v.name for v in views)
                keep = {names_sorted[i] for i in (22, 25, 28)}
                views = [v for v in views if v.name in keep]
                write_known_model(folder, views)
                populate_scene_images(folder, views, src)
            out[name] = (folder, None)
        elif name in ("synthetic", "synthetic3"):
            cfg = (SyntheticSceneConfig(seed=3, kind="object", num_views=8, write_known_cameras=True) if name == "synthetic"
                   else SyntheticSceneConfig(seed=7, kind="object", num_views=3, arc_deg=105, width=384, height=384,
                                             write_known_cameras=True))
            if not (folder / "sparse").exists():
                syn = generate_scene(folder, cfg)
            else:
                from murre.scene.synthetic import load_synthetic_scene

                syn = load_synthetic_scene(folder)
            out[name] = (folder, syn.load_depth)
        else:
            raise SystemExit(f"unknown scene {name!r}")
    return out


def measure(folder: Path, gt, overrides: dict, work: Path) -> dict:
    from murre.depth.sparse import load_view_points, sparse_path
    from murre.sfm import run_sfm

    t0 = time.perf_counter()
    res = run_sfm(folder, _options(overrides), work_dir=work, force=True, log=lambda s: None)
    seconds = time.perf_counter() - t0
    r = res.summary["reconstruction"]
    rel = []
    for im in res.reconstruction.images.values():
        if gt is None:
            break
        vp = load_view_points(sparse_path(res.work_dir, im.name))
        d, m = vp.rasterize()
        g = gt(im.name)
        m &= g > 0
        rel.append(np.abs(d[m] - g[m]) / g[m])
    e = np.concatenate(rel) * 100 if rel else np.array([np.nan])
    return {"points": r["points"], "per_view": r["mean_observations_per_image"], "track": r["mean_track_length"],
            "reproj": r["mean_reprojection_error"], "p50": float(np.median(e)), "p90": float(np.percentile(e, 90)),
            "over5": float(np.mean(e > 5) * 100) if gt is not None else float("nan"),
            "s_per_view": seconds / r["total_images"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["fountain", "dtu24", "synthetic", "synthetic3"])
    ap.add_argument("--variants", nargs="+", default=["colmap", "+two_view", "+two_view+known", "sift", "dense"],
                    help=f"names from {list(VARIANTS)} or NAME=key:value,key:value")
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("MURRE_SHARED_DATA", REPO.parent / "shared" / "data")))
    ap.add_argument("--work", type=Path, default=None, help="scratch folder (default: a temporary one)")
    ap.add_argument("--repeats", type=int, default=1)
    a = ap.parse_args(argv)
    variants = {}
    for v in a.variants:
        if "=" in v:
            name, spec = v.split("=", 1)
            kv = [p.split(":", 1) for p in spec.split(",") if p]
            variants[name] = {k: _parse(val) for k, val in kv}
        else:
            variants[v] = VARIANTS[v]
    tmp = None
    work = a.work
    if work is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_sfm_")
        work = Path(tmp.name)
    work.mkdir(parents=True, exist_ok=True)
    scenes = prepare_scenes(a.scenes, a.data, work / "scenes")
    print(f"CPU: {cpu_description()}")
    rows = {}
    for rep in range(a.repeats):  # interleaved: every variant once per repeat
        for sname, (folder, gt) in scenes.items():
            for vname, ov in variants.items():
                m = measure(folder, gt, ov, work / "runs" / sname / vname.replace("+", "p"))
                rows.setdefault((sname, vname), []).append(m)
                print(f"  [{rep + 1}/{a.repeats}] {sname} {vname}: {m['points']} points, {m['per_view']:.0f}/view, "
                      f"median {m['p50']:.2f} %, {m['s_per_view']:.2f} s/view", flush=True)
    print("\n| scene | variant | points | points/view | track | median rel. err % | p90 % | > 5 % (share) | "
          "reproj. px | s/view |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for (sname, vname), ms in rows.items():
        m = ms[-1]
        t = float(np.median([x["s_per_view"] for x in ms]))
        print(f"| {sname} | {vname} | {m['points']} | {m['per_view']:.0f} | {m['track']:.2f} | {m['p50']:.2f} | "
              f"{m['p90']:.2f} | {m['over5']:.2f} | {m['reproj']:.3f} | {t:.2f} |")
    if tmp is not None:
        tmp.cleanup()
    return 0


def _parse(v: str):
    for f in (int, float):
        try:
            return f(v)
        except ValueError:
            pass
    return {"true": True, "false": False, "none": None}.get(v.lower(), v)


if __name__ == "__main__":
    from murre.core.cli import run_main

    run_main(main, "rerun the benchmark")
