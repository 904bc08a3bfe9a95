#!/usr/bin/env python
"""SfM for a scene folder: features, matching, triangulation (known poses) or mapping, undistortion,
per-view sparse points.  Results are cached in the work folder (default SCENE_DIR/murre)."""
import argparse
import sys
from pathlib import Path

from murre.scene import SceneError
from murre.sfm import SfmOptions, run_sfm
from murre.sfm.features import CAMERA_MODES
from murre.sfm.matching import MATCHERS
from murre.sfm.reconstruction import MAPPERS


def main(argv=None) -> int:
    d = SfmOptions()
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("scene_dir", type=Path)
    ap.add_argument("--work-dir", type=Path, default=None, help="default: SCENE_DIR/murre")
    ap.add_argument("--matcher", default=d.matcher, choices=MATCHERS)
    ap.add_argument("--mapper", default=d.mapper, choices=MAPPERS, help="when poses are unknown")
    ap.add_argument("--camera-model", default=d.camera_model, help="COLMAP model for images without known cameras")
    ap.add_argument("--camera-mode", default=d.camera_mode, choices=CAMERA_MODES)
    ap.add_argument("--max-num-features", type=int, default=d.max_num_features)
    ap.add_argument("--ignore-known-poses", action="store_true", help="map from images alone even if sparse/ exists")
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--force", action="store_true", help="recompute every stage")
    a = ap.parse_args(argv)
    opts = SfmOptions(matcher=a.matcher, mapper=a.mapper, camera_model=a.camera_model, camera_mode=a.camera_mode,
                      max_num_features=a.max_num_features, use_known_poses=not a.ignore_known_poses, seed=a.seed)
    try:
        run_sfm(a.scene_dir, opts, work_dir=a.work_dir, force=a.force)
    except SceneError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    from murre import signals

    with signals.cli("finished SfM stages are kept; rerun to resume"):
        sys.exit(main())
