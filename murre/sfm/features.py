"""SIFT feature extraction into a COLMAP database (pycolmap)."""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

import numpy as np

from murre.scene import list_images

CAMERA_MODES = ("auto", "single", "per_folder", "per_image")
SPARSE_VIEWS = 5  # known-pose scenes with at most this many images get the sparse-view SIFT settings ("auto")
SPARSE_VIEW_FEATURES = 32768
DEFAULT_FEATURES = 8192
SPARSE_VIEW_RATIO = 0.9
DEFAULT_RATIO = 0.8
# "auto": one shared camera per (sub-folder, image size) group -- the usual case of one physical camera per
# folder, without assuming that all images share one camera.  The other modes are COLMAP's.


def _quiet_colmap() -> None:
    import pycolmap

    pycolmap.logging.minloglevel = 2  # warnings and errors only


def seed_database_from_model(database: Path | str, rec) -> None:
    """Write the cameras, rigs, frames and images of a known reconstruction into a new database,
    keeping their ids, so that features extracted afterwards attach to them (known-pose SfM)."""
    import pycolmap

    db = pycolmap.Database.open(str(database))
    try:
        for c in rec.cameras.values():
            db.write_camera(c, use_camera_id=True)
        for r in rec.rigs.values():
            db.write_rig(r, use_rig_id=True)
        for f in rec.frames.values():
            db.write_frame(f, use_frame_id=True)
        for im in rec.images.values():
            db.write_image(im, use_image_id=True)
            if im.has_pose:  # the known camera centre as a position prior: enables spatial matching
                prior = pycolmap.PosePrior()
                prior.corr_data_id = pycolmap.data_t(
                    sensor_id=pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=im.camera_id), id=im.image_id)
                prior.position = np.asarray(im.projection_center(), dtype=np.float64)
                prior.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
                db.write_pose_prior(prior)
    finally:
        db.close()


def resolve_sift_settings(max_num_features: int | str, affine_shape: bool | str, max_ratio: float | str,
                          num_images: int, known_poses: bool) -> tuple[int, bool, float]:
    """(features per image, affine shape + domain-size pooling, ratio-test threshold) of a scene.

    ``auto`` sizes them to the image count when the poses are known: with few views every point counts,
    baselines are wide and matching is cheap (few pairs), so <= SPARSE_VIEWS known-pose images get 32768
    affine-covariant, domain-size-pooled SIFT features matched with a ratio test of 0.9 (on DTU scan24's 3
    views: 14 -> 106 points per view); other scenes keep COLMAP's 8192 plain SIFT features and 0.8 (the
    affine / domain-size-pooled extraction costs 4-7x per image and buys little once views are dense)."""
    sparse = known_poses and num_images <= SPARSE_VIEWS
    n = (SPARSE_VIEW_FEATURES if sparse else DEFAULT_FEATURES) if max_num_features == "auto" else int(max_num_features)
    a = sparse if affine_shape == "auto" else bool(affine_shape)
    r = (SPARSE_VIEW_RATIO if sparse else DEFAULT_RATIO) if max_ratio == "auto" else float(max_ratio)
    return n, a, r


def camera_groups(image_names: Sequence[str], sizes: dict[str, tuple[int, int]]) -> list[list[str]]:
    """Images that share a camera in ``auto`` mode: same sub-folder and same size."""
    groups: dict[tuple, list[str]] = {}
    for n in image_names:
        groups.setdefault((str(Path(n).parent), sizes[n]), []).append(n)
    return list(groups.values())


def extract_features(
    database: Path | str,
    image_dir: Path | str,
    image_names: Sequence[str],
    sizes: dict[str, tuple[int, int]] | None = None,
    camera_model: str = "SIMPLE_RADIAL",
    camera_mode: str = "auto",
    camera_params: str = "",
    max_num_features: int = 8192,
    max_image_size: int = 3200,
    num_threads: int = -1,
    affine_shape: bool = False,
) -> None:
    """SIFT features for ``image_names``; images already in the database keep their camera.

    ``affine_shape``: affine-covariant keypoints with domain-size pooling (slower, more matches across wide
    baselines)."""
    import pycolmap

    _quiet_colmap()
    if camera_mode not in CAMERA_MODES:
        raise ValueError(f"camera_mode must be one of {CAMERA_MODES}, got {camera_mode!r}")
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    if camera_params:
        reader.camera_params = camera_params
    opts = pycolmap.FeatureExtractionOptions()
    opts.num_threads = num_threads
    opts.max_image_size = max_image_size
    opts.sift.max_num_features = max_num_features
    opts.sift.estimate_affine_shape = bool(affine_shape)
    opts.sift.domain_size_pooling = bool(affine_shape)
    if camera_mode == "auto":
        if sizes is None:
            raise ValueError("camera_mode 'auto' needs the image sizes")
        calls = [(g, pycolmap.CameraMode.SINGLE) for g in camera_groups(image_names, sizes)]
    else:
        calls = [(list(image_names), getattr(pycolmap.CameraMode, camera_mode.upper()))]
    for names, mode in calls:
        pycolmap.extract_features(
            str(database), str(image_dir), image_names=list(names), camera_mode=mode, reader_options=reader,
            extraction_options=opts, device=pycolmap.Device.cpu,
        )


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="Extract SIFT features into a COLMAP database.")
    ap.add_argument("--database", required=True, type=Path)
    ap.add_argument("--images", required=True, type=Path)
    ap.add_argument("--camera-model", default="SIMPLE_RADIAL")
    ap.add_argument("--camera-mode", default="auto", choices=CAMERA_MODES)
    ap.add_argument("--max-num-features", type=int, default=8192)
    a = ap.parse_args(argv)

    import cv2

    names = list_images(a.images)
    sizes = {n: cv2.imread(str(a.images / n), cv2.IMREAD_UNCHANGED).shape[1::-1] for n in names}
    extract_features(a.database, a.images, names, sizes, a.camera_model, a.camera_mode,
                     max_num_features=a.max_num_features)


if __name__ == "__main__":
    main()
