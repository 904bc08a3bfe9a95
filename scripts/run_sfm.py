#!/usr/bin/env python
"""SfM for a scene folder: features, matching, triangulation (known poses) or mapping, undistortion,
per-view sparse points.  Results are cached in the work folder (default SCENE_DIR/murre).

--matcher dense (or loftr with --loftr-weights DIR) matches neighbouring views densely instead of SIFT;
both need the scene's known cameras (SCENE_DIR/sparse/0)."""
import argparse
import sys
from pathlib import Path

from murre.scene import SceneError
from murre.sfm import SfmOptions, run_sfm
from murre.sfm.dense import DenseOptions
from murre.sfm.features import CAMERA_MODES
from murre.sfm.learned import LoftrOptions
from murre.sfm.matching import MATCHERS
from murre.sfm.reconstruction import MAPPERS


def _int_or_auto(s: str):
    if s == "auto":
        return s
    try:
        return int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer or 'auto', got {s!r}") from None


def main(argv=None) -> int:
    d = SfmOptions()
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("scene_dir", type=Path)
    ap.add_argument("--work-dir", type=Path, default=None, help="default: SCENE_DIR/murre")
    ap.add_argument("--matcher", default=d.matcher, choices=MATCHERS)
    ap.add_argument("--mapper", default=d.mapper, choices=MAPPERS, help="when poses are unknown")
    ap.add_argument("--camera-model", default=d.camera_model, help="COLMAP model for images without known cameras")
    ap.add_argument("--camera-mode", default=d.camera_mode, choices=CAMERA_MODES)
    ap.add_argument("--max-num-features", type=_int_or_auto, default=d.max_num_features,
                    help="SIFT features per image, or auto (sized to the image count)")
    ap.add_argument("--dense-grid-step", type=int, default=d.dense.grid_step,
                    help="matcher dense: keypoint grid spacing in pixels (0 = auto)")
    ap.add_argument("--dense-neighbors", type=int, default=d.dense.num_neighbors,
                    help="matcher dense/loftr: views paired with each view")
    ap.add_argument("--loftr-weights", default=None, help="matcher loftr: local folder or file with LoFTR weights")
    ap.add_argument("--ignore-known-poses", action="store_true", help="map from images alone even if sparse/ exists")
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--force", action="store_true", help="recompute every stage")
    a = ap.parse_args(argv)
    opts = SfmOptions(matcher=a.matcher, mapper=a.mapper, camera_model=a.camera_model, camera_mode=a.camera_mode,
                      max_num_features=a.max_num_features, use_known_poses=not a.ignore_known_poses, seed=a.seed,
                      dense=DenseOptions(grid_step=a.dense_grid_step, num_neighbors=a.dense_neighbors),
                      loftr=LoftrOptions(weights=a.loftr_weights))
    try:
        opts.validate()
        run_sfm(a.scene_dir, opts, work_dir=a.work_dir, force=a.force)
    except (SceneError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    from murre import signals

    with signals.cli("finished SfM stages are kept; rerun to resume"):
        sys.exit(main())
