"""Sparse reconstruction: triangulation from known poses, or incremental / global mapping."""
from __future__ import annotations

import argparse
import shutil
from pathlib import Path
from typing import Sequence

from murre.scene import read_model, write_model

MAPPERS = ("incremental", "global")


def triangulate_known(known_rec, database: Path | str, image_dir: Path | str, out_dir: Path | str,
                      two_view_tracks: bool = True, min_angle_deg: float = 5.0):
    """Triangulate points from the database's verified matches with the poses of ``known_rec`` kept fixed.

    ``two_view_tracks``: keep points observed by two images only (COLMAP ignores such tracks by default,
    which leaves sparse view sets with almost no points).  ``min_angle_deg``: the smallest triangulation
    angle of a point, when it is created and in the final filter (COLMAP's default is 1.5)."""
    import pycolmap

    pycolmap.logging.minloglevel = 2
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rec = pycolmap.Reconstruction(known_rec)  # copy: the caller's model stays point-free
    opts = pycolmap.IncrementalPipelineOptions()
    opts.triangulation.ignore_two_view_tracks = not two_view_tracks
    opts.triangulation.min_angle = float(min_angle_deg)
    opts.mapper.filter_min_tri_angle = float(min_angle_deg)
    return pycolmap.triangulate_points(rec, str(database), str(image_dir), str(out_dir),
                                       clear_points=True, options=opts, refine_intrinsics=False)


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
