"""Augmentations that keep image, GT depth and sparse SfM points consistent.

Geometry is applied to the three together, in COLMAP's continuous pixel convention (pixel ``i`` spans
``[i, i+1)``): a horizontal flip maps ``u -> W - u`` (pixel ``i`` -> ``W - 1 - i``), a crop at ``(x0, y0)``
maps ``u -> u - x0``, a scale ``s`` maps ``u -> s u``.  Point *values* (depths) never change.
Photometric jitter touches the image only; sparse-point dropout removes points only.
Every random choice is drawn from the ``numpy.random.Generator`` passed in, so a sample is a pure
function of (frame, seed): the batch sampler hands each item its own seed and runs are reproducible
and resumable.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from murre.depth.sparse import ViewPoints

__all__ = ["AugmentationConfig", "hflip", "drop_points", "color_jitter"]


@dataclass
class AugmentationConfig:
    """``hflip``: probability of a horizontal flip.  ``point_dropout``: probability that a sample drops
    points; the fraction dropped is uniform in ``point_dropout_range``; at least ``min_points`` are kept.
    ``random_crop``: crops at a random offset instead of the centre (when the frame is larger than the
    training resolution after scaling).  ``brightness`` / ``contrast``: max relative jitter (0 = off)."""

    hflip: float = 0.5
    point_dropout: float = 0.5
    point_dropout_range: tuple[float, float] = (0.0, 0.7)
    min_points: int = 16
    random_crop: bool = False
    brightness: float = 0.0
    contrast: float = 0.0

    def __post_init__(self):
        if not 0 <= self.hflip <= 1 or not 0 <= self.point_dropout <= 1:
            raise ValueError("augmentation probabilities must be in [0, 1]")
        lo, hi = self.point_dropout_range
        if not 0 <= lo <= hi < 1:
            raise ValueError(f"point_dropout_range must satisfy 0 <= lo <= hi < 1, got {self.point_dropout_range}")
        self.point_dropout_range = (float(lo), float(hi))


def hflip(image: np.ndarray, depth: np.ndarray, points: ViewPoints) -> tuple[np.ndarray, np.ndarray, ViewPoints]:
    """Mirror image (H, W, 3), depth (H, W) and points (``u -> W - u``) left-right."""
    W = image.shape[1]
    if points.width != W or depth.shape[1] != W:
        raise ValueError("image, depth and points must have the same width")
    p = ViewPoints(points.name, points.width, points.height, W - points.u, points.v.copy(), points.z,
                   points.error, points.track, points.point3D_id)
    return np.ascontiguousarray(image[:, ::-1]), np.ascontiguousarray(depth[:, ::-1]), p


def drop_points(points: ViewPoints, fraction: float, rng: np.random.Generator, min_points: int = 0) -> ViewPoints:
    """Remove a random ``fraction`` of the points, keeping at least ``min(min_points, len)``."""
    n = len(points)
    keep_n = max(int(round(n * (1.0 - fraction))), min(min_points, n))
    if keep_n >= n:
        return points
    keep = np.zeros(n, bool)
    keep[rng.choice(n, size=keep_n, replace=False)] = True
    return points.subset(keep)


def color_jitter(image: np.ndarray, rng: np.random.Generator, brightness: float, contrast: float) -> np.ndarray:
    """Image in [0, 1]: ``(x - mean) * c + mean * b`` with ``b, c`` uniform in ``1 +- amount``; clipped."""
    if brightness <= 0 and contrast <= 0:
        return image
    b = 1.0 + rng.uniform(-brightness, brightness) if brightness > 0 else 1.0
    c = 1.0 + rng.uniform(-contrast, contrast) if contrast > 0 else 1.0
    m = float(image.mean())
    return np.clip((image - m) * c + m * b, 0.0, 1.0).astype(np.float32)
