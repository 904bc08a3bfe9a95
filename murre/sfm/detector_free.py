"""Detector-free matching for known cameras (``sfm.matcher=dense|loftr``): neighbouring view pairs, their
correspondences from the dense or the learned matcher on the images' keypoint grids, written to the COLMAP
database (:mod:`murre.sfm.correspondences`) and verified against the known poses."""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from murre.core.errors import SceneError, SfmError
from murre.sfm.correspondences import assemble, verify_known_poses, write_correspondences
from murre.sfm.dense import FINE_GRID_CELLS, FINE_GRID_MAX_ERROR, dense_pair_matches, known_view_pairs
from murre.sfm.learned import learned_pair_matches
from murre.sfm.reconstruction import Triangulation, mean_angular_error, triangulate_known

__all__ = ["match_detector_free"]

# the grid probe's triangulation: COLMAP's angle, two-view tracks kept (the reconstruction stage's first pass under
# the defaults, sfm.min_triangulation_angle=auto and sfm.two_view_tracks=true, which then reuses it)
PROBE_MIN_ANGLE = 1.5
PROBE_TWO_VIEW_TRACKS = True


def match_detector_free(known_rec, image_dir: Path | str, database: Path | str, matcher: str, dense_opts,
                        loftr_opts=None, num_threads: int = -1, log=print) -> tuple[dict, Triangulation | None]:
    """``sfm.matcher=dense|loftr`` for known cameras: pairs of neighbouring views, their correspondences on
    the images' keypoint grids, written to ``database`` and verified against the known poses.

    ``database`` must hold the known model's cameras and images (their ids are the model's).  The dense
    matcher's automatic grid (``grid_step=0``) matches on the coarse grid, triangulates those matches (COLMAP's
    1.5 deg, two-view tracks kept) and, when the points' mean reprojection error is under
    :data:`~murre.sfm.dense.FINE_GRID_MAX_ERROR` of the focal length, matches again on the fine grid
    (``stats['grid_probe']`` says what it measured).

    Returns (stats, the probe's :class:`~murre.sfm.reconstruction.Triangulation` when the database holds the
    matches it triangulated, i.e. the coarse grid was kept; else None): the reconstruction stage's first pass
    when its settings are the probe's."""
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
    if matcher not in ("dense", "loftr"):
        raise ValueError(f"detector-free matcher must be dense or loftr, got {matcher!r}")

    def match(**kw):
        if matcher == "dense":
            grids, pms, st = dense_pair_matches(known_rec, pairs, dense_opts, read_gray, log, **kw)
        else:
            grids, pms, st = learned_pair_matches(known_rec, pairs, loftr_opts, read_gray, log)
        kps, ms = assemble(grids, pms)
        write_correspondences(database, kps, ms)
        verify_known_poses(known_rec, database, dense_opts.max_error, num_threads=num_threads)
        return st, kps, ms

    stats, keypoints, matches = match()
    kept = None
    if matcher == "dense" and dense_opts.grid_step == 0:
        with tempfile.TemporaryDirectory(dir=Path(database).parent, prefix=".tmp_grid_probe_") as tmp:
            probe = triangulate_known(known_rec, database, image_dir, tmp, two_view_tracks=PROBE_TWO_VIEW_TRACKS,
                                      min_angle_deg=PROBE_MIN_ANGLE)
        error = mean_angular_error(probe)
        refine = error is not None and error < FINE_GRID_MAX_ERROR
        coarse = stats["grid_step"]
        log(f"[sfm] dense grid: the coarse grid's points reproject {error or 0:.2g} x the focal length off on "
            f"average ({'<' if refine else '>='} {FINE_GRID_MAX_ERROR:g}): "
            + ("matching again on the fine grid" if refine else "the coarse grid is kept"))
        if refine:
            stats, keypoints, matches = match(cells=FINE_GRID_CELLS)
        elif probe is not None:
            kept = Triangulation(probe, PROBE_TWO_VIEW_TRACKS, PROBE_MIN_ANGLE)
        stats["grid_probe"] = {"coarse_grid_step": coarse, "mean_angular_error": error, "refined": refine,
                               "max_error": FINE_GRID_MAX_ERROR}
    import pycolmap

    db = pycolmap.Database.open(str(database))
    try:
        inliers = int(db.num_inlier_matches())
    finally:
        db.close()
    stats.update(matches=int(sum(len(m) for m in matches.values())), verified_matches=inliers,
                 keypoints_per_image=float(np.mean([len(k) for k in keypoints.values()])),
                 seconds_matching=time.perf_counter() - t0)
    return stats, kept
