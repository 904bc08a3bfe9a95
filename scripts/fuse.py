#!/usr/bin/env python
"""Fuse a scene's depth maps (WORK/depth/<name>.npy, from predict_depth.py or reconstruct.py) into
WORK/mesh.ply (TSDF) and WORK/points.ply (consistency-checked point cloud), in the scene's coordinates.

    python scripts/fuse.py SCENE_DIR [key=value ...]
    python scripts/fuse.py SCENE_DIR work_dir=W fusion=coarse fusion.method=tsdf fusion.tsdf.voxel_size=0.01

The options are reconstruct's: the same config (configs/reconstruct.yaml, the ``fusion`` group whose
schema is ``murre.reconstruct.FusionOptions``), the same keys and the same defaults, so this script and
the fusion stage of ``scripts/reconstruct.py`` give the same mesh from the same depth.  Only ``fusion.*``,
``work_dir`` and ``progress`` are used.  Sizes are in scene units; left out, they are derived from the
extent of the SfM points.  Bad input stops with a one-line error and exit code 2.
"""
from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def parse(argv: list[str]):
    """``(scene, work_dir, FusionOptions, progress)`` from ``SCENE_DIR [key=value ...]``: reconstruct's
    config composed with the overrides (the one schema; raises ConfigError / SceneError, one line)."""
    from murre.reconstruct import options_from_argv

    scene_dir, opts = options_from_argv(argv, "python scripts/fuse.py SCENE_DIR [work_dir=W] [fusion.method=tsdf] ...")
    work = Path(opts.work_dir) if opts.work_dir else scene_dir / "murre"
    return scene_dir, work, opts.fusion, bool(opts.progress)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0
    from murre.core.errors import SceneError, UsageError
    from murre.reconstruct import fuse_work_dir

    try:
        scene_dir, work, fusion, progress = parse(argv)
        if not scene_dir.is_dir():
            raise SceneError(f"{scene_dir}: scene folder does not exist")
        stats = fuse_work_dir(work, fusion, progress=progress)
    except (UsageError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for kind, name in (("tsdf", "mesh.ply"), ("points", "points.ply")):
        if kind in stats:
            print(f"wrote {work / name}")
    return 0


if __name__ == "__main__":
    from murre.core import signals

    with signals.cli("the outputs are written atomically; rerun to fuse again"):
        sys.exit(main())
