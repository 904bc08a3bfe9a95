"""Feature matching with geometric verification (pycolmap): exhaustive, sequential or spatial."""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

MATCHERS = ("auto", "exhaustive", "sequential", "spatial")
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
) -> None:
    """Match all pairs chosen by ``matcher`` and verify them geometrically (two-view geometry).

    ``spatial`` uses the images' position priors in the database (GPS / known positions).
    """
    import pycolmap

    pycolmap.logging.minloglevel = 2
    mopts = pycolmap.FeatureMatchingOptions()
    mopts.num_threads = num_threads
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(str(database), matching_options=mopts, device=pycolmap.Device.cpu)
    elif matcher == "sequential":
        p = pycolmap.SequentialPairingOptions()
        p.overlap = sequential_overlap
        pycolmap.match_sequential(str(database), matching_options=mopts, pairing_options=p,
                                  device=pycolmap.Device.cpu)
    elif matcher == "spatial":
        p = pycolmap.SpatialPairingOptions()
        p.max_num_neighbors = spatial_max_neighbors
        p.max_distance = spatial_max_distance
        pycolmap.match_spatial(str(database), matching_options=mopts, pairing_options=p,
                               device=pycolmap.Device.cpu)
    else:
        raise ValueError(f"matcher must be exhaustive, sequential or spatial here, got {matcher!r}")


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="Match features in a COLMAP database.")
    ap.add_argument("--database", required=True, type=Path)
    ap.add_argument("--matcher", default="exhaustive", choices=MATCHERS[1:])
    a = ap.parse_args(argv)
    match_features(a.database, a.matcher)


if __name__ == "__main__":
    main()
