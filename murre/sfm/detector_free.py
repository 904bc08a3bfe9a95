"""Detector-free matching for known cameras (``sfm.matcher=dense|loftr``): neighbouring view pairs, their
correspondences from the dense or the learned matcher on the images' keypoint grids, written to the COLMAP
database (:mod:`murre.sfm.correspondences`) and verified against the known poses."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from murre.core.errors import SceneError, SfmError
from murre.sfm.correspondences import assemble, verify_known_poses, write_correspondences
from murre.sfm.dense import dense_pair_matches, known_view_pairs
from murre.sfm.learned import learned_pair_matches

__all__ = ["match_detector_free"]


def match_detector_free(known_rec, image_dir: Path | str, database: Path | str, matcher: str, dense_opts,
                        loftr_opts=None, num_threads: int = -1, log=print) -> dict:
    """``sfm.matcher=dense|loftr`` for known cameras: pairs of neighbouring views, their correspondences on
    the images' keypoint grids, written to ``database`` and verified against the known poses.

    ``database`` must hold the known model's cameras and images (their ids are the model's)."""
    import cv2

    ids = sorted(known_rec.images)
    images = [known_rec.images[i] for i in ids]
    cache: dict[int, np.ndarray] = {}

    def read_gray(k: int) -> np.ndarray:
        if k not in cache:
            p = Path(image_dir) / images[k].name
            img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION)
            if img is None:
                raise SceneError(f"{p}: cannot decode image")
            cam = known_rec.cameras[images[k].camera_id]
            if img.shape[::-1] != (cam.width, cam.height):
                raise SceneError(f"{p}: image is {img.shape[1]}x{img.shape[0]} but its camera is "
                                 f"{cam.width}x{cam.height}")
            cache[k] = img
        return cache[k]

    t0 = time.perf_counter()
    pairs = known_view_pairs(known_rec, dense_opts)
    if not pairs:
        raise SfmError(f"{image_dir}: sfm.matcher={matcher} found no pair of views to match (triangulation angles "
                       f"outside [{dense_opts.min_angle_deg}, {dense_opts.max_angle_deg}] deg or no overlap)")
    if matcher == "dense":
        grids, pms, stats = dense_pair_matches(known_rec, pairs, dense_opts, read_gray, log)
    elif matcher == "loftr":
        grids, pms, stats = learned_pair_matches(known_rec, pairs, loftr_opts, read_gray, log)
    else:
        raise ValueError(f"detector-free matcher must be dense or loftr, got {matcher!r}")
    keypoints, matches = assemble(grids, pms)
    write_correspondences(database, keypoints, matches)
    verify_known_poses(known_rec, database, dense_opts.max_error, num_threads=num_threads)
    import pycolmap

    db = pycolmap.Database.open(str(database))
    try:
        inliers = int(db.num_inlier_matches())
    finally:
        db.close()
    stats.update(matches=int(sum(len(m) for m in matches.values())), verified_matches=inliers,
                 keypoints_per_image=float(np.mean([len(k) for k in keypoints.values()])),
                 seconds_matching=time.perf_counter() - t0)
    return stats
