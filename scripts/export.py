#!/usr/bin/env python
"""Export a reconstruction (a murre work folder) for NeRF / Gaussian-splatting tools or as plain depth maps.

    python scripts/export.py WORK_DIR --format nerfstudio   # WORK/export/nerfstudio/transforms.json (+ images, depth, PLY)
    python scripts/export.py WORK_DIR --format colmap       # WORK/export/colmap/{sparse/0,images,depths}
    python scripts/export.py WORK_DIR --format depth        # WORK/export/depth/{sfm,metres}/<stem>.npy|.png

See murre/export.py and docs/reconstruct.md ("Exports") for the conventions and the commands that read
each export.  Bad input stops with a one-line error and exit code 2.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    from murre.core.errors import UsageError
    from murre.export import FORMATS, ExportOptions, export

    d = ExportOptions()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("work_dir", type=Path, help="the work folder (SCENE/murre by default)")
    ap.add_argument("--format", required=True, choices=FORMATS)
    ap.add_argument("--out", type=Path, help="output folder (default WORK_DIR/export/<format>; replaced)")
    ap.add_argument("--frame", default=d.frame, choices=["sfm", "metric"],
                    help="frame and units of poses, points and depth (metric: needs the GT alignment or --metric-scale)")
    ap.add_argument("--points", default=d.points, choices=["auto", "mesh", "points", "sfm"],
                    help="3D points from the fused mesh (sampled), points.ply or the SfM points (auto: first found)")
    ap.add_argument("--num-points", type=int, default=d.num_points)
    ap.add_argument("--images", default=d.images, choices=["link", "copy", "none"], help="images beside the export")
    ap.add_argument("--gt-unit-m", type=float, default=d.gt_unit_m, help="metres per ground-truth unit (DTU: 0.001)")
    ap.add_argument("--metric-scale", type=float, help="metres per SfM unit (overrides the GT alignment)")
    ap.add_argument("--track-tolerance", type=float, default=d.track_tolerance,
                    help="colmap: relative depth agreement for a point to be in a view's track")
    ap.add_argument("--seed", type=int, default=d.seed)
    args = ap.parse_args(argv)
    opts = ExportOptions(frame=args.frame, points=args.points, num_points=args.num_points, images=args.images,
                         gt_unit_m=args.gt_unit_m, metric_scale=args.metric_scale,
                         track_tolerance=args.track_tolerance, seed=args.seed)
    try:
        export(args.work_dir, args.format, args.out, opts)
    except (UsageError, ValueError) as e:  # SceneError, SfmError, ExportError: one line naming the file
        print(f"error: {str(e).splitlines()[0]}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    from murre.core.cli import run_main

    run_main(main, "the export is built in a temporary folder and renamed into place; rerun to export")
