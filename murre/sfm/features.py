"""SIFT feature extraction into a COLMAP database (pycolmap)."""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

CAMERA_MODES = ("auto", "single", "per_folder", "per_image")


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
    finally:
        db.close()


def extract_features(
    database: Path | str,
    image_dir: Path | str,
    image_names: Sequence[str],
    camera_model: str = "SIMPLE_RADIAL",
    camera_mode: str = "auto",
    camera_params: str = "",
    max_num_features: int = 8192,
    max_image_size: int = 3200,
    num_threads: int = -1,
) -> None:
    """SIFT features for ``image_names``; images already in the database keep their camera."""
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
    pycolmap.extract_features(
        str(database), str(image_dir), image_names=list(image_names),
        camera_mode=getattr(pycolmap.CameraMode, camera_mode.upper()), reader_options=reader,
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
    from murre.scene import list_images

    extract_features(a.database, a.images, list_images(a.images), a.camera_model, a.camera_mode,
                     max_num_features=a.max_num_features)


if __name__ == "__main__":
    main()
