#!/usr/bin/env python
"""SfM for a scene folder: features, matching, triangulation (known poses) or mapping, undistortion,
per-view sparse points.  Results are cached in the work folder (default SCENE_DIR/murre).

    python scripts/run_sfm.py SCENE_DIR [key=value ...]
    python scripts/run_sfm.py SCENE_DIR sfm.matcher=dense sfm.dense.num_neighbors=6 work_dir=W force=[sfm]

The options are the SfM stage's of scripts/reconstruct.py: the same config (configs/reconstruct.yaml, the
``sfm`` group whose schema is ``murre.sfm.SfmOptions``), keys and defaults.  Only ``sfm.*``, ``work_dir``
and ``force`` (``[sfm]`` or ``[all]``: recompute every SfM stage) are used.  ``sfm.matcher=dense`` (or
``loftr`` with ``sfm.loftr.weights=DIR``) matches neighbouring views densely instead of SIFT; both need the
scene's known cameras (SCENE_DIR/sparse/0).  Bad input stops with a one-line error and exit code 2."""
import sys

from murre.core.cli import run_main
from murre.reconstruct import options_from_argv
from murre.sfm import run_sfm

USAGE = "python scripts/run_sfm.py SCENE_DIR [sfm.matcher=dense] ..."


def main(argv: list[str] | None = None) -> int:
    scene_dir, opts = options_from_argv(sys.argv[1:] if argv is None else argv, USAGE)
    run_sfm(scene_dir, opts.sfm, work_dir=opts.work_dir, force="sfm" in opts.force)
    return 0


if __name__ == "__main__":
    run_main(main, "finished SfM stages are kept; rerun to resume", doc=__doc__, catch=(ValueError,))
