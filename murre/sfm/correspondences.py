"""Correspondences from a detector-free matcher -> COLMAP keypoints and matches (pycolmap database).

A matcher returns, per ordered pair (anchor, other), the indices of the anchor image's *grid* keypoints it
matched and the matched positions in the other image.  The grid of an image is fixed (the same in every
pair), so a grid keypoint matched in several pairs is one COLMAP keypoint with several correspondences and
COLMAP's tracks can span more than two views; matched positions in the other image become that image's
extra keypoints.  Keypoints no match uses are dropped.  Everything is vectorised over matches.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class PairMatches:
    anchor: int  # image id whose grid keypoints are matched
    other: int  # image id of the matched positions
    grid_index: np.ndarray  # (M,) int, indices into the anchor's grid
    other_xy: np.ndarray  # (M, 2) float, COLMAP pixel coordinates in the other image


def grid_points(width: int, height: int, step: int) -> np.ndarray:
    """Centres of the ``step`` x ``step`` cells of a width x height image, (G, 2) float32 (x, y), row-major,
    in COLMAP's pixel convention."""
    xs = (np.arange(width // step) + 0.5) * step
    ys = (np.arange(height // step) + 0.5) * step
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel()], 1).astype(np.float32)


def assemble(grids: dict[int, np.ndarray], pair_matches: list[PairMatches],
             ) -> tuple[dict[int, np.ndarray], dict[tuple[int, int], np.ndarray]]:
    """Per-image keypoints (N, 2) float32 and per-pair matches (M, 2) uint32 keyed (id1, id2), id1 < id2.

    Image ``i``'s keypoints are its used grid points (in grid order) followed by the positions other images'
    grid points were matched to in it (in the order of ``pair_matches``)."""
    extra: dict[int, list[np.ndarray]] = {i: [] for i in grids}
    extra_start: list[int] = []  # raw index of each PairMatches' first extra keypoint in its other image
    raw_size = {i: len(g) for i, g in grids.items()}
    used = {i: np.zeros(len(g), bool) for i, g in grids.items()}
    for pm in pair_matches:
        extra_start.append(raw_size[pm.other])
        raw_size[pm.other] += len(pm.grid_index)
        extra[pm.other].append(np.asarray(pm.other_xy, np.float32).reshape(-1, 2))
        used[pm.anchor][np.asarray(pm.grid_index, np.int64)] = True
    keypoints, new_index = {}, {}
    for i, g in grids.items():
        keep = np.concatenate([used[i], np.ones(raw_size[i] - len(g), bool)])
        new_index[i] = np.cumsum(keep) - 1
        keypoints[i] = np.concatenate([g[used[i]], *extra[i]]).astype(np.float32).reshape(-1, 2)
    parts: dict[tuple[int, int], list[np.ndarray]] = {}
    for pm, start in zip(pair_matches, extra_start):
        a = new_index[pm.anchor][np.asarray(pm.grid_index, np.int64)]
        o = new_index[pm.other][start + np.arange(len(pm.grid_index))]
        key, m = ((pm.anchor, pm.other), np.stack([a, o], 1)) if pm.anchor < pm.other else \
            ((pm.other, pm.anchor), np.stack([o, a], 1))
        parts.setdefault(key, []).append(m)
    matches = {k: np.concatenate(v).astype(np.uint32) for k, v in parts.items()}
    return keypoints, {k: m for k, m in matches.items() if len(m)}


def write_correspondences(database: Path | str, keypoints: dict[int, np.ndarray],
                          matches: dict[tuple[int, int], np.ndarray]) -> None:
    """Replace the database's keypoints, descriptors, matches and two-view geometries by these.

    Every pair gets an empty (unverified) two-view geometry: :func:`verify_known_poses` fills them in."""
    import pycolmap

    db = pycolmap.Database.open(str(database))
    try:
        db.clear_matches()
        db.clear_two_view_geometries()
        db.clear_descriptors()
        db.clear_keypoints()
        for i, kp in keypoints.items():
            db.write_keypoints(int(i), np.ascontiguousarray(kp, np.float32).reshape(-1, 2))
        for (i, j), m in matches.items():
            db.write_matches(int(i), int(j), np.ascontiguousarray(m, np.uint32))
            db.write_two_view_geometry(int(i), int(j), pycolmap.TwoViewGeometry())
    finally:
        db.close()


def verify_known_poses(rec, database: Path | str, max_error: float = 4.0, min_num_inliers: int = 15,
                       num_threads: int = -1) -> None:
    """COLMAP's guided geometric verification: each pair's two-view geometry is the relative pose of the
    known cameras, and its inliers are the matches within ``max_error`` px of their epipolar lines."""
    import pycolmap

    pycolmap.logging.minloglevel = 2
    opts = pycolmap.TwoViewGeometryOptions()
    opts.ransac.max_error = float(max_error)
    opts.min_num_inliers = int(min_num_inliers)
    opts.detect_watermark = False  # known poses: a pair is never a watermark
    pycolmap.guided_geometric_verification(rec, str(database), two_view_geometry_options=opts,
                                           num_threads=num_threads)
