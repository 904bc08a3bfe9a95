"""Sparse reconstruction: triangulation from known poses, or incremental / global mapping."""
from __future__ import annotations

import argparse
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from murre.scene import point_table, read_model, write_model

MAPPERS = ("incremental", "global")


# sfm.min_triangulation_angle=auto: triangulate at COLMAP's 1.5 deg, then drop the points whose triangulation angle
# is under AUTO_ANGLE_FRACTION x the scene's median one (their depth error, which grows as 1 / angle, is more than
# 5x the median point's), the threshold clipped to AUTO_ANGLE_RANGE.  Video with small baselines (7-Scenes) keeps
# COLMAP's 1.5 deg, a capture around an object (fountain) 2.5-3.3 deg, wide baselines 5.  A quarter instead of a
# fifth lost 1.5 % F on 7-Scenes with the dense matcher (1.8 deg there): docs/measurements/sfm.md, 2026-12-21
AUTO_ANGLE_FRACTION = 0.2
AUTO_ANGLE_RANGE = (1.5, 5.0)


def auto_angle_rule() -> list:
    """The rule of ``min_triangulation_angle=auto`` as data, for the fingerprints of what it decides."""
    return [AUTO_ANGLE_FRACTION, list(AUTO_ANGLE_RANGE)]


def point_triangulation_angles(rec) -> tuple[np.ndarray, np.ndarray]:
    """(point3D ids, their triangulation angles in degrees): over pairs of a point's rays (camera centre to point),
    the largest angle, each pair's folded to at most 90 deg as COLMAP's triangulation and its filter test it."""
    t = point_table(rec)
    image_ids = np.array(sorted(rec.images), np.int64)
    centers = np.array([np.asarray(rec.images[int(i)].projection_center(), np.float64) for i in image_ids])
    out = np.zeros(len(t.ids))
    if not len(t.ids):
        return t.ids, out
    rays = centers[np.searchsorted(image_ids, t.obs_image)] - t.xyz[t.obs_point]
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    first = np.cumsum(t.track_length) - t.track_length
    slot = np.arange(len(t.obs_point)) - first[t.obs_point]  # an element's place in its point's track
    for c0 in range(0, len(t.ids), 4096):  # padded (points, L, 3) blocks: bounded memory
        c1 = min(c0 + 4096, len(t.ids))
        e0, e1 = first[c0], first[c1 - 1] + t.track_length[c1 - 1]
        n = t.track_length[c0:c1]
        L = int(n.max())
        block = np.zeros((c1 - c0, L, 3))
        block[t.obs_point[e0:e1] - c0, slot[e0:e1]] = rays[e0:e1]
        dots = np.einsum("pic,pjc->pij", block, block)
        pad = np.arange(L)[None, :] >= n[:, None]
        dots[pad[:, :, None] | pad[:, None, :]] = 1.0
        # COLMAP's CalculateTriangulationAngle: min(angle, 180 deg - angle) = arccos(|cos|)
        out[c0:c1] = np.degrees(np.arccos(np.clip(np.abs(dots).min(axis=(1, 2)), 0.0, 1.0)))
    return t.ids, out


def auto_min_angle(angles: np.ndarray) -> float:
    """The threshold (degrees) ``min_triangulation_angle=auto`` uses for points with these triangulation angles."""
    if len(angles) == 0:
        return AUTO_ANGLE_RANGE[0]
    return float(np.clip(AUTO_ANGLE_FRACTION * np.median(angles), *AUTO_ANGLE_RANGE))


def mean_angular_error(rec) -> float | None:
    """The mean over the model's points of their mean reprojection error (COLMAP's), divided by the median focal
    length of its registered views' cameras (radians, so comparable across image sizes); None without points."""
    if rec is None or not rec.num_points3D():
        return None
    focal = np.median([rec.images[i].camera.mean_focal_length() for i in rec.reg_image_ids()])
    return float(rec.compute_mean_reprojection_error() / focal)


@dataclass
class Triangulation:
    """A triangulation of a database's matches with the known poses fixed, as COLMAP made it (no angle filter
    of ours): the model and the two settings it was made with."""

    model: object  # pycolmap.Reconstruction
    two_view_tracks: bool
    min_angle_deg: float

    def serves(self, two_view_tracks: bool, min_angle_deg: float | str) -> bool:
        """Whether this is the first pass of :func:`triangulate_known` with these settings."""
        return self.model is not None and \
            (self.two_view_tracks, self.min_angle_deg) == (bool(two_view_tracks), _first_angle(min_angle_deg))


def _first_angle(min_angle_deg: float | str) -> float:
    """The angle :func:`triangulate_known` triangulates at (``auto``: COLMAP's, before the scene's own filter)."""
    return AUTO_ANGLE_RANGE[0] if min_angle_deg == "auto" else float(min_angle_deg)


def triangulate_known(known_rec, database: Path | str, image_dir: Path | str, out_dir: Path | str,
                      two_view_tracks: bool = True, min_angle_deg: float | str = "auto", stats: dict | None = None,
                      first_pass: Triangulation | None = None):
    """Triangulate points from the database's verified matches with the poses of ``known_rec`` kept fixed.

    ``two_view_tracks``: keep points observed by two images only (COLMAP ignores such tracks by default,
    which leaves sparse view sets with almost no points).  ``min_angle_deg``: the smallest triangulation
    angle of a point, when it is created and in the final filter (COLMAP's default is 1.5); ``"auto"``: the
    scene's own (:func:`auto_min_angle` of the angles of the points triangulated at 1.5 deg).  ``stats``
    receives ``min_triangulation_angle`` (the threshold used, degrees) and ``median_triangulation_angle``.
    ``first_pass``: a :class:`Triangulation` of the same database and poses made before (the dense grid's
    probe), used instead of triangulating again when it :meth:`~Triangulation.serves` these settings
    (COLMAP's triangulation is deterministic: the model is the same; ``stats['first_pass_reused']`` says so)."""
    import pycolmap

    pycolmap.logging.minloglevel = 2
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    auto = min_angle_deg == "auto"
    first = _first_angle(min_angle_deg)
    reuse = first_pass is not None and first_pass.serves(two_view_tracks, min_angle_deg)
    if reuse:
        rec = pycolmap.Reconstruction(first_pass.model)  # copy: the filter below deletes points
    else:
        rec = pycolmap.Reconstruction(known_rec)  # copy: the caller's model stays point-free
        opts = pycolmap.IncrementalPipelineOptions()
        opts.triangulation.ignore_two_view_tracks = not two_view_tracks
        opts.triangulation.min_angle = first
        opts.mapper.filter_min_tri_angle = first
        rec = pycolmap.triangulate_points(rec, str(database), str(image_dir), str(out_dir),
                                          clear_points=True, options=opts, refine_intrinsics=False)
    used = first
    if rec is not None and rec.num_points3D() and (auto or stats is not None):  # (the grid probe needs neither)
        ids, angles = point_triangulation_angles(rec)
        if auto:
            used = auto_min_angle(angles)
            for pid in ids[angles < used]:
                rec.delete_point3D(int(pid))
        if stats is not None:
            stats["median_triangulation_angle"] = float(np.median(angles))
    if stats is not None:
        stats["min_triangulation_angle"] = used
        if first_pass is not None:
            stats["first_pass_reused"] = reuse
    return rec


def map_unknown(database: Path | str, image_dir: Path | str, out_dir: Path | str,
                mapper: str = "incremental", seed: int = 0, num_threads: int = -1, min_num_matches: int = 15,
                abs_pose_min_num_inliers: int = 30):
    """Incremental (default) or global mapping; returns the model with most registered images or None."""
    import pycolmap

    pycolmap.logging.minloglevel = 2
    if mapper not in MAPPERS:
        raise ValueError(f"mapper must be one of {MAPPERS}, got {mapper!r}")
    out_dir = Path(out_dir)
    if out_dir.exists():
        shutil.rmtree(out_dir)
    out_dir.mkdir(parents=True)
    pycolmap.set_random_seed(seed)
    if mapper == "incremental":
        opts = pycolmap.IncrementalPipelineOptions()
        opts.random_seed = seed
        opts.num_threads = num_threads
        opts.min_num_matches = min_num_matches
        opts.mapper.abs_pose_min_num_inliers = abs_pose_min_num_inliers
        models = pycolmap.incremental_mapping(str(database), str(image_dir), str(out_dir), options=opts)
    else:
        opts = pycolmap.GlobalPipelineOptions()
        opts.random_seed = seed
        opts.num_threads = num_threads
        opts.min_num_matches = min_num_matches
        models = pycolmap.global_mapping(str(database), str(image_dir), str(out_dir), options=opts)
    if not models:
        return None
    return max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="Map (unknown poses) or triangulate (--known MODEL).")
    ap.add_argument("--database", required=True, type=Path)
    ap.add_argument("--images", required=True, type=Path)
    ap.add_argument("--output", required=True, type=Path)
    ap.add_argument("--known", type=Path, help="COLMAP model with known poses: triangulate only")
    ap.add_argument("--mapper", default="incremental", choices=MAPPERS)
    a = ap.parse_args(argv)

    if a.known:
        rec = triangulate_known(read_model(a.known), a.database, a.images, a.output / "tmp")
    else:
        rec = map_unknown(a.database, a.images, a.output / "tmp", a.mapper)
    if rec is None:
        raise SystemExit("error: no model could be reconstructed")
    write_model(rec, a.output / "model")
    print(rec.summary())


if __name__ == "__main__":
    main()
