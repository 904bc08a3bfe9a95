#!/usr/bin/env python
"""Fuse a scene's depth maps (WORK/depth/<name>.npy, from predict_depth.py or reconstruct.py) into
WORK/mesh.ply (TSDF) and WORK/points.ply (consistency-checked point cloud), in the scene's coordinates.

    python scripts/fuse.py SCENE_DIR [key=value ...]
    python scripts/fuse.py SCENE_DIR work_dir=W fusion=coarse fusion.method=tsdf fusion.tsdf.voxel_size=0.01

The options are reconstruct's: the same config (configs/reconstruct.yaml, the ``fusion`` group whose
schema is ``murre.fusion.work.FusionOptions``), the same keys and the same defaults, so this script and
the fusion stage of ``scripts/reconstruct.py`` give the same mesh from the same depth.  Only ``fusion.*``,
``work_dir`` and ``progress`` are used.  Sizes are in scene units; left out, they are derived from the
extent of the SfM points.  Bad input stops with a one-line error and exit code 2.
"""
from __future__ import annotations

import sys
from pathlib import Path

from murre.core.cli import run_main
from murre.core.errors import SceneError
from murre.fusion import fuse_work_dir
from murre.reconstruct import options_from_argv

USAGE = "python scripts/fuse.py SCENE_DIR [work_dir=W] [fusion.method=tsdf] ..."


def parse(argv: list[str]):
    """``(scene, work_dir, FusionOptions, progress)`` from ``SCENE_DIR [key=value ...]``: reconstruct's
    config composed with the overrides (the one schema; raises ConfigError / SceneError, one line)."""
    scene_dir, opts = options_from_argv(argv, USAGE)
    work = Path(opts.work_dir) if opts.work_dir else scene_dir / "murre"
    return scene_dir, work, opts.fusion, bool(opts.progress)


def main(argv: list[str] | None = None) -> int:
    scene_dir, work, fusion, progress = parse(sys.argv[1:] if argv is None else argv)
    if not scene_dir.is_dir():
        raise SceneError(f"{scene_dir}: scene folder does not exist")
    stats = fuse_work_dir(work, fusion, progress=progress)
    for kind, name in (("tsdf", "mesh.ply"), ("points", "points.ply")):
        if kind in stats:
            print(f"wrote {work / name}")
    return 0


if __name__ == "__main__":
    run_main(main, "the outputs are written atomically; rerun to fuse again", doc=__doc__, catch=(ValueError,))
