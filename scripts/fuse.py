#!/usr/bin/env python
"""Fuse a scene's depth maps (WORK/depth/<name>.npy, from predict_depth.py or reconstruct.py) into
WORK/mesh.ply (TSDF) and WORK/points.ply (consistency-checked point cloud), in the scene's coordinates.

    python scripts/fuse.py SCENE_DIR [--work-dir WORK] [--method both|tsdf|points] [--voxel-size 0.01] ...

Sizes are in scene units; left out, they are derived from the extent of the SfM points (the SfM scale is
arbitrary when the poses were unknown).  Bad input stops with a one-line error and exit code 2.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def main(argv=None) -> int:
    from murre.fusion.points import PointFusionOptions
    from murre.fusion.tsdf import TsdfOptions

    from murre.reconstruct import FusionOptions

    t, p, f = TsdfOptions(), PointFusionOptions(), FusionOptions()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene_dir", type=Path)
    ap.add_argument("--work-dir", type=Path, help="default: SCENE_DIR/murre")
    ap.add_argument("--method", default="both", choices=["both", "tsdf", "points"])
    g = ap.add_argument_group("TSDF")
    g.add_argument("--voxel-size", type=float, help="scene units (default: extent / --voxel-divisions)")
    g.add_argument("--voxel-divisions", type=int, default=t.voxel_divisions)
    g.add_argument("--trunc-voxels", type=float, default=t.trunc_voxels)
    g.add_argument("--depth-max", type=float, help="scene units (default: --depth-max-factor x extent)")
    g.add_argument("--depth-max-factor", type=float, default=t.depth_max_factor)
    g.add_argument("--weight-threshold", type=float, default=t.weight_threshold)
    g.add_argument("--uncertainty-weights", action="store_true", help="per-pixel weights from the uncertainty maps")
    g.add_argument("--no-floater-removal", action="store_true")
    g.add_argument("--floater-min-weight", type=float, default=t.floater_min_weight)
    g.add_argument("--floater-min-views", type=int, default=t.floater_min_views)
    g.add_argument("--min-component-triangles", type=int, default=t.min_component_triangles)
    g.add_argument("--device", default=t.device, help="auto | cpu | cuda | cuda:N")
    g.add_argument("--max-blocks", type=int, help="voxel blocks per spatial chunk (default: from --max-memory-gb)")
    g.add_argument("--max-memory-gb", type=float, default=t.max_memory_gb)
    ap.add_argument("--max-resolution", type=int, default=f.max_resolution,
                    help="read depth maps with a longer side above this downscaled (0: full size)")
    g = ap.add_argument_group("point cloud")
    g.add_argument("--num-neighbors", type=int, default=p.num_neighbors)
    g.add_argument("--min-consistent", type=int, default=p.min_consistent)
    g.add_argument("--max-reprojection-px", type=float, default=p.max_reprojection_px)
    g.add_argument("--max-relative-depth", type=float, default=p.max_relative_depth)
    g.add_argument("--stride", type=int, default=p.stride)
    g.add_argument("--keep-all-points", action="store_true",
                   help="every consistent pixel (default: one point per TSDF voxel)")
    g.add_argument("--points-voxel-size", type=float, help="voxel of the point downsampling (default: the TSDF voxel)")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    a = ap.parse_args(argv)

    from murre.reconstruct import FusionOptions, fuse_work_dir
    from murre.scene import SceneError

    tsdf = TsdfOptions(voxel_size=a.voxel_size, voxel_divisions=a.voxel_divisions, trunc_voxels=a.trunc_voxels,
                       depth_max=a.depth_max, depth_max_factor=a.depth_max_factor, weight_threshold=a.weight_threshold,
                       uncertainty_weights=a.uncertainty_weights,
                       floater_min_weight=0.0 if a.no_floater_removal else a.floater_min_weight,
                       floater_min_views=a.floater_min_views, min_component_triangles=a.min_component_triangles,
                       device=a.device, max_blocks=a.max_blocks, max_memory_gb=a.max_memory_gb)
    pts = PointFusionOptions(num_neighbors=a.num_neighbors, min_consistent=a.min_consistent,
                             max_reprojection_px=a.max_reprojection_px, max_relative_depth=a.max_relative_depth,
                             stride=a.stride, keep_all=a.keep_all_points, voxel_size=a.points_voxel_size)
    work = a.work_dir or a.scene_dir / "murre"
    try:
        if not a.scene_dir.is_dir():
            raise SceneError(f"{a.scene_dir}: scene folder does not exist")
        stats = fuse_work_dir(work, FusionOptions(method=a.method, max_resolution=a.max_resolution, tsdf=tsdf,
                                                  points=pts), progress=not a.quiet)
    except (SceneError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for kind, name in (("tsdf", "mesh.ply"), ("points", "points.ply")):
        if kind in stats:
            print(f"wrote {work / name}")
    return 0


if __name__ == "__main__":
    from murre import signals

    with signals.cli("the outputs are written atomically; rerun to fuse again"):
        sys.exit(main())
