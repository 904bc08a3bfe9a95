"""Feature matching with geometric verification (pycolmap): exhaustive, sequential or spatial SIFT matching;
the detector-free matchers (``dense``, ``loftr``, known cameras only) live in :mod:`murre.sfm.correspondences`."""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

SIFT_MATCHERS = ("exhaustive", "sequential", "spatial")
DETECTOR_FREE_MATCHERS = ("dense", "loftr")
MATCHERS = ("auto", *SIFT_MATCHERS, *DETECTOR_FREE_MATCHERS)
EXHAUSTIVE_MAX_IMAGES = 150


def resolve_matcher(matcher: str, num_images: int) -> str:
    if matcher not in MATCHERS:
        raise ValueError(f"matcher must be one of {MATCHERS}, got {matcher!r}")
    if matcher == "auto":
        return "exhaustive" if num_images <= EXHAUSTIVE_MAX_IMAGES else "sequential"
    return matcher


def match_features(
    database: Path | str,
    matcher: str = "exhaustive",
    num_threads: int = -1,
    sequential_overlap: int = 10,
    spatial_max_neighbors: int = 50,
    spatial_max_distance: float = 100.0,
    guided_matching: bool = False,
    max_error: float = 4.0,
    max_ratio: float = 0.8,
    known_rec=None,
) -> None:
    """Match all pairs chosen by ``matcher`` and verify them geometrically (two-view geometry).

    ``spatial`` uses the images' position priors in the database (GPS / known positions).
    ``guided_matching``: after verification, match again along the verified epipolar geometry (more matches).
    ``max_error``: RANSAC inlier threshold of the verification (px; COLMAP's default 4).
    ``max_ratio``: Lowe's ratio test (COLMAP's default 0.8).
    ``known_rec``: verify against these known poses instead of estimating each pair's geometry (COLMAP's
    guided geometric verification: the inliers are the matches within ``max_error`` of their epipolar lines).
    """
    import pycolmap

    pycolmap.logging.minloglevel = 2
    mopts = pycolmap.FeatureMatchingOptions()
    mopts.num_threads = num_threads
    mopts.guided_matching = bool(guided_matching) and known_rec is None
    mopts.sift.max_ratio = float(max_ratio)
    mopts.skip_geometric_verification = known_rec is not None
    vopts = pycolmap.TwoViewGeometryOptions()
    vopts.ransac.max_error = float(max_error)
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(str(database), matching_options=mopts, verification_options=vopts,
                                  device=pycolmap.Device.cpu)
    elif matcher == "sequential":
        p = pycolmap.SequentialPairingOptions()
        p.overlap = sequential_overlap
        pycolmap.match_sequential(str(database), matching_options=mopts, pairing_options=p,
                                  verification_options=vopts, device=pycolmap.Device.cpu)
    elif matcher == "spatial":
        p = pycolmap.SpatialPairingOptions()
        p.max_num_neighbors = spatial_max_neighbors
        p.max_distance = spatial_max_distance
        pycolmap.match_spatial(str(database), matching_options=mopts, pairing_options=p,
                               verification_options=vopts, device=pycolmap.Device.cpu)
    else:
        raise ValueError(f"matcher must be exhaustive, sequential or spatial here, got {matcher!r}")
    if known_rec is not None:
        vopts.detect_watermark = False
        pycolmap.guided_geometric_verification(known_rec, str(database), two_view_geometry_options=vopts,
                                               num_threads=num_threads)


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="Match features in a COLMAP database.")
    ap.add_argument("--database", required=True, type=Path)
    ap.add_argument("--matcher", default="exhaustive", choices=SIFT_MATCHERS)
    ap.add_argument("--guided", action="store_true", help="guided matching")
    a = ap.parse_args(argv)
    match_features(a.database, a.matcher, guided_matching=a.guided)


if __name__ == "__main__":
    main()
