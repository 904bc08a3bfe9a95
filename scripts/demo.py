#!/usr/bin/env python
"""The demo: a synthetic scene the project generates itself, reconstructed end to end from its images alone
(unknown poses) with ``murre.reconstruct`` (scripts/reconstruct.py): SfM -> sparse depth -> depth -> fusion
-> mesh, then compared with the scene's ground truth (cameras, depth maps, mesh) after a similarity alignment.

Without a checkpoint (``--checkpoint`` or $MURRE_CHECKPOINT) the depth is the KNN-densified SfM baseline.

    python scripts/demo.py [--out demo_out] [--seed 0] [--views 12] [--kind object|room] [--checkpoint DIR]
"""
import argparse
import os
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("demo_out"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--kind", default="object", choices=["object", "room"])
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--checkpoint", default=os.environ.get("MURRE_CHECKPOINT"), help="Murre checkpoint folder")
    ap.add_argument("--thresholds", type=float, nargs="+", default=[0.02, 0.05, 0.1], help="F-score thresholds (m)")
    ap.add_argument("overrides", nargs="*", help="extra reconstruct overrides (key=value)")
    a = ap.parse_args(argv)

    from murre.core.geometry import umeyama
    from murre.depth.sparse import load_view_points, sparse_path
    from murre.reconstruct import load_config, reconstruct
    from murre.scene import invert_pose, views_from_reconstruction
    from murre.scene.synthetic import SyntheticSceneConfig, generate_scene
    from murre.sfm import load_sfm

    t0 = time.perf_counter()
    scene_dir = a.out / "scene"
    print(f"[demo] generating a synthetic '{a.kind}' scene ({a.views} views, {a.width}x{a.height}, seed {a.seed}) "
          f"in {scene_dir}")
    syn = generate_scene(scene_dir, SyntheticSceneConfig(seed=a.seed, kind=a.kind, num_views=a.views, width=a.width,
                                                         height=a.height))
    overrides = [f"work_dir={a.out / 'work'}", f"evaluation.thresholds=[{','.join(map(str, a.thresholds))}]",
                 f"model.checkpoint={a.checkpoint}" if a.checkpoint else "model.checkpoint=null", *a.overrides]
    print(f"[demo] reconstructing from the images alone: scripts/reconstruct.py {scene_dir} {' '.join(overrides)}")
    res = reconstruct(scene_dir, load_config(overrides))  # UsageError: one line and exit 2 (run_main)

    # ground-truth comparison: cameras (after a similarity), per-view sparse and dense depth, the mesh
    sfm = load_sfm(res.work_dir)
    est = views_from_reconstruction(sfm.reconstruction)
    gt = {v.name: v for v in syn.views}
    A = np.array([v.center for v in est])
    B = np.array([invert_pose(gt[v.name].cam_from_world)[:, 3] for v in est])
    s, R, t = umeyama(A, B)
    cam_err = np.linalg.norm(s * A @ R.T + t - B, axis=1)
    radius = float(np.linalg.norm(B - B.mean(0), axis=1).mean())
    m = res.metrics or {}
    per_view = (m.get("depth") or {}).get("views", {})
    print()
    print(f"{'view':<14} {'points':>6} {'sparse rel.err':>14} {'depth AbsRel':>12} {'delta1':>7}")
    sparse_rel = []
    for v in est:
        vp = load_view_points(sparse_path(res.work_dir, v.name))
        g = syn.load_depth(v.name)
        d, valid = vp.rasterize(g.shape[1], g.shape[0])
        ok = valid & (g > 0)
        sr = float(np.median(np.abs(d[ok] * s - g[ok]) / g[ok])) if ok.any() else float("nan")
        sparse_rel.append(sr)
        pv = per_view.get(v.name, {})
        print(f"{v.name:<14} {len(vp):>6} {100 * sr:>13.2f}% {pv.get('abs_rel', float('nan')):>12.3f} "
              f"{pv.get('delta1', float('nan')):>7.3f}")
    print()
    print(f"[demo] cameras: {len(est)}/{len(syn.views)} registered, median centre error "
          f"{100 * np.median(cam_err) / radius:.2f} % of the camera-ring radius (similarity scale {s:.4g})")
    dm = (m.get("depth") or {}).get("mean", {})
    src = "KNN-densified SfM depth (baseline, no checkpoint)" if res.is_baseline else "Murre depth"
    print(f"[demo] sparse depth: median relative error {100 * np.nanmedian(sparse_rel):.2f} %; {src}: AbsRel "
          f"{dm.get('abs_rel', float('nan')):.3f}, delta1 {dm.get('delta1', float('nan')):.3f}")
    if m.get("mesh"):
        print("[demo] mesh vs the GT mesh (after the similarity alignment, cropped to its box, GT surface seen by "
              "some view):")
        print(f"{'threshold (m)':>14} {'accuracy':>9} {'completeness':>12} {'precision':>9} {'recall':>7} {'F-score':>8}")
        for thr, mm in m["mesh"].items():
            print(f"{thr:>14} {mm['accuracy']:>9.4f} {mm['completeness']:>12.4f} {mm['precision']:>9.3f} "
                  f"{mm['recall']:>7.3f} {mm['fscore']:>8.3f}")
    print(f"[demo] mesh: {res.mesh_path}   points: {res.points_path}")
    print(f"[demo] report: {res.report_path}")
    print(f"[demo] finished in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    from murre.core.cli import run_main

    run_main(main, "rerun to resume")
