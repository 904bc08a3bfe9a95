#!/usr/bin/env python
"""The demo: a synthetic scene the project generates itself, run through the pipeline's geometric stages
from images alone (unknown poses): SfM -> per-view sparse depth -> conditioning (normalise, KNN-densify,
distance map) -> alignment, compared with the scene's ground truth.

    python scripts/demo.py [--out demo_out] [--seed 0] [--views 12]
"""
import argparse
import sys
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("demo_out"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--kind", default="object", choices=["object", "room"])
    a = ap.parse_args(argv)

    from murre.align import align_depth
    from murre.conditioning import build_conditioning
    from murre.geometry import umeyama
    from murre.scene import SceneError, invert_pose, views_from_reconstruction
    from murre.sfm import SfmOptions, run_sfm
    from murre.sparse import load_view_points, sparse_path
    from murre.synthetic import SyntheticSceneConfig, generate_scene
    from murre.vis import colorize, draw_points, save_rgb

    t0 = time.perf_counter()
    scene_dir = a.out / "scene"
    print(f"[demo] generating a synthetic '{a.kind}' scene ({a.views} views, seed {a.seed}) in {scene_dir}")
    syn = generate_scene(scene_dir, SyntheticSceneConfig(seed=a.seed, kind=a.kind, num_views=a.views))
    try:
        res = run_sfm(scene_dir, SfmOptions(), work_dir=a.out / "work")
    except SceneError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    rec = res.reconstruction

    # SfM cameras vs ground truth, after a similarity transform (the SfM scale is arbitrary)
    gt = {v.name: v for v in syn.views}
    est = views_from_reconstruction(rec)
    A = np.array([v.center for v in est])
    B = np.array([invert_pose(gt[v.name].cam_from_world)[:, 3] for v in est])
    s, R, t = umeyama(A, B)
    cam_err = np.linalg.norm(s * A @ R.T + t - B, axis=1)
    extent = float(np.linalg.norm(B - B.mean(0), axis=1).mean())

    import cv2

    rows = []
    vis_dir = a.out / "views"
    for v in est:
        vp = load_view_points(sparse_path(res.work_dir, v.name))
        depth, valid = vp.rasterize()
        tc = time.perf_counter()
        cond = build_conditioning(depth, valid, k=3)
        ms = 1e3 * (time.perf_counter() - tc)
        dense = cond.normalization.denormalize(cond.dense)  # KNN-densified SfM depth (the baseline)
        aligned, fit = align_depth(dense, depth, valid, method="ransac")
        g = np.load(syn.depth_path(v.name))
        img = cv2.cvtColor(cv2.imread(str(res.image_dir / v.name)), cv2.COLOR_BGR2RGB)
        if g.shape != dense.shape:  # undistortion may change the image size; compare at GT size
            aligned = cv2.resize(aligned, g.shape[::-1], interpolation=cv2.INTER_NEAREST)
            depth = cv2.resize(depth, g.shape[::-1], interpolation=cv2.INTER_NEAREST)
            valid = depth > 0
        m = g > 0
        scaled = aligned * s  # into GT units
        absrel = float(np.mean(np.abs(scaled[m] - g[m]) / g[m]))
        sp = valid & m
        sparse_rel = float(np.median(np.abs(depth[sp] * s - g[sp]) / g[sp])) if sp.any() else float("nan")
        rows.append((v.name, len(vp), sparse_rel, absrel, fit.scale, ms))
        lo, hi = np.percentile(g[m], [2, 98])
        panel = np.concatenate([
            draw_points(img, vp.u, vp.v, vp.z),
            colorize(scaled, m, lo, hi),
            colorize(cond.distance, None, 0, float(cond.distance.max()), cmap="magma"),
            colorize(np.abs(scaled - g) / np.maximum(g, 1e-6), m, 0, 0.2, cmap="inferno"),
        ], axis=1) if img.shape[:2] == g.shape else colorize(scaled, m, lo, hi)
        save_rgb(vis_dir / f"{Path(v.name).stem}.png", panel)

    print()
    print(f"{'view':<14} {'points':>6} {'sparse rel.err':>14} {'densified AbsRel':>16} {'cond. ms':>8}")
    for name, n, sr, ar, _, ms in rows:
        print(f"{name:<14} {n:>6} {100 * sr:>13.2f}% {ar:>16.3f} {ms:>8.1f}")
    sr = np.nanmedian([r[2] for r in rows])
    ar = np.mean([r[3] for r in rows])
    print()
    print(f"[demo] cameras: {len(est)}/{len(syn.views)} registered, median centre error "
          f"{100 * np.median(cam_err) / extent:.2f} % of the camera-ring radius")
    print(f"[demo] sparse depth: median relative error {100 * sr:.2f} %; KNN-densified depth AbsRel {ar:.3f} "
          f"(the baseline the depth model improves on)")
    print(f"[demo] panels (image + points | densified depth | distance map | relative error) in {vis_dir}")
    print(f"[demo] finished in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
