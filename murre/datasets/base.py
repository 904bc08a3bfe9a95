"""Frame sources and the one training-sample transform every dataset shares.

A :class:`FrameSource` knows a dataset's published layout: it lists frames and reads, per frame, the
image (float RGB in [0, 1]), the GT *planar* depth (0 or non-finite = invalid) and the view's sparse
SfM points (:class:`murre.depth.sparse.ViewPoints`, written once by ``scripts/prepare_training_data.py``).
:func:`make_sample` turns these into a training sample, identically for every dataset:

1. scale so the frame covers the training resolution, then crop (centre, or random when asked); the
   image is resized with area/bilinear filtering, the GT depth with nearest (exact pixel centres),
   the points by their continuous coordinates (``u' = u * W'/W - x0``);
2. augment: horizontal flip (image, depth and points together), sparse-point dropout, colour jitter;
3. rasterise the points at the training resolution (nearest point wins a pixel);
4. when the source's GT and SfM units differ (SfM with unknown scale), scale the GT by the median of
   ``z_sfm / z_gt`` over the points (``gt_scale="median"``);
5. :func:`murre.depth.conditioning.build_conditioning` -- the same code inference runs -- gives the
   normalisation range (d_min, d_max), the KNN-densified map and the distance map;
6. the GT depth is normalised with *that view's SfM range* (clipped to [0, 1]), so the model learns to
   predict at the SfM scale; invalid GT pixels are filled with the densified conditioning (they are
   masked out of the loss) so the VAE never sees holes.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from murre.datasets.augmentation import AugmentationConfig, color_jitter, drop_points, hflip
from murre.depth.conditioning import build_conditioning
from murre.depth.sparse import ViewPoints

__all__ = ["FrameRef", "FrameSource", "SampleError", "DataError", "MISSING_SCENES", "make_sample", "FrameDataset",
           "read_split_file",
           "fit_geometry", "GT_SCALES"]

log = logging.getLogger(__name__)

GT_SCALES = ("none", "median")


class SampleError(ValueError):
    """A frame cannot give a usable training sample (too few points, no valid GT, ...)."""


@dataclass(frozen=True)
class FrameRef:
    """One frame of a source: ``scene`` and the image ``name`` inside it (unique within the source)."""

    scene: str
    name: str
    extra: tuple = ()

    @property
    def key(self) -> str:
        return f"{self.scene}/{self.name}"


class DataError(ValueError):
    """Training/validation data is missing or unusable (one line naming the folder or file)."""


#: what a source does with a scene its split names but the data folder lacks
MISSING_SCENES = ("error", "skip")


def check_missing_scenes(source: str, missing: Sequence[str], where, mode: str) -> None:
    """Raise :class:`DataError` (``mode="error"``) or log (``"skip"``) the scenes a split names that do
    not exist under ``where``."""
    if not missing:
        return
    more = f" (+{len(missing) - 3} more)" if len(missing) > 3 else ""
    msg = f"{where}: {len(missing)} scene(s) of the {source} split do not exist: {', '.join(missing[:3])}{more}"
    if mode == "skip":
        log.warning("%s; skipped (missing_scenes=skip)", msg)
        return
    raise DataError(msg + " (set missing_scenes: skip on the source to leave them out)")


class FrameSource:
    """Base class of the dataset readers.  Subclasses implement the ``list_frames`` / ``load_*`` methods."""

    name: str = "source"
    gt_scale: str = "none"

    def __init__(self) -> None:
        self._frames: list[FrameRef] | None = None

    # -- to implement -----------------------------------------------------------------------
    def list_frames(self) -> list[FrameRef]:
        raise NotImplementedError

    def load_image(self, frame: FrameRef) -> np.ndarray:
        """(H, W, 3) float32 RGB in [0, 1]."""
        raise NotImplementedError

    def load_depth(self, frame: FrameRef) -> np.ndarray:
        """(H, W) float32 planar depth (camera z); 0 or non-finite where invalid."""
        raise NotImplementedError

    def load_points(self, frame: FrameRef) -> ViewPoints | None:
        """The view's sparse SfM points at the image's native resolution, or None if it has none."""
        raise NotImplementedError

    def prepare(self, log: Callable[[str], None] = print, force: bool = False, shard: tuple[int, int] = (0, 1)) -> dict:
        """Compute whatever the source needs once (sparse SfM points); resumable per scene.  ``shard``
        ``(k, n)``: only the scenes whose index i satisfies ``i % n == k`` (parallel preparation)."""
        return {}

    # -- shared -------------------------------------------------------------------------------
    def frames(self) -> list[FrameRef]:
        if self._frames is None:
            self._frames = list(self.list_frames())
        return self._frames

    def refresh(self) -> None:
        self._frames = None

    def __len__(self) -> int:
        return len(self.frames())

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r})"


def read_split_file(path, comment: str = "#") -> list[list[str]]:
    """Non-empty, non-comment lines of a split file, split on whitespace."""

    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: split file not found")
    try:
        text = p.read_text()
    except OSError as e:
        raise DataError(f"{p}: cannot read split file ({e.strerror or type(e).__name__})") from None
    rows = []
    for line in text.splitlines():
        line = line.split(comment, 1)[0].strip()
        if line:
            rows.append(line.split())
    if not rows:
        raise DataError(f"{p}: split file lists nothing (empty or only comments)")
    return rows


def fit_geometry(H0: int, W0: int, H: int, W: int, rng: np.random.Generator | None = None,
                 random_crop: bool = False) -> tuple[int, int, int, int]:
    """(scaled H, scaled W, crop x0, crop y0): scale so (H0, W0) covers (H, W) keeping the aspect ratio
    (Hypersim 768x1024 -> 384x512 is a pure 0.5 scale; 3D Ken Burns 512x512 -> 384x512 a centre crop)."""
    s = max(H / H0, W / W0)
    Hs, Ws = max(H, int(round(H0 * s))), max(W, int(round(W0 * s)))
    if random_crop and rng is not None:
        x0 = int(rng.integers(0, Ws - W + 1))
        y0 = int(rng.integers(0, Hs - H + 1))
    else:
        x0, y0 = (Ws - W) // 2, (Hs - H) // 2
    return Hs, Ws, x0, y0


def _resize_image(img: np.ndarray, Hs: int, Ws: int) -> np.ndarray:
    import cv2

    if img.shape[:2] == (Hs, Ws):
        return img
    shrink = Hs < img.shape[0] or Ws < img.shape[1]
    return cv2.resize(img, (Ws, Hs), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def _resize_depth(depth: np.ndarray, Hs: int, Ws: int) -> np.ndarray:
    import cv2

    if depth.shape == (Hs, Ws):
        return depth
    return cv2.resize(depth, (Ws, Hs), interpolation=cv2.INTER_NEAREST_EXACT)


def _transform_points(p: ViewPoints, sx: float, sy: float, x0: int, y0: int, W: int, H: int) -> ViewPoints:
    u = p.u * sx - x0
    v = p.v * sy - y0
    keep = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    q = ViewPoints(p.name, W, H, u, v, p.z, p.error, p.track, p.point3D_id)
    return q.subset(keep) if not keep.all() else q


def make_sample(
    image: np.ndarray,
    depth: np.ndarray,
    points: ViewPoints,
    resolution: Sequence[int],
    rng: np.random.Generator | None = None,
    augmentation: AugmentationConfig | None = None,
    conditioning: dict | None = None,
    gt_scale: str = "none",
    min_points: int = 8,
    min_valid_fraction: float = 0.05,
) -> dict[str, Any]:
    """One training/validation sample as numpy arrays (see the module docstring for the steps).

    ``image`` (H0, W0, 3) in [0, 1], ``depth`` (H0, W0) planar depth, ``points`` at (W0, H0);
    ``resolution`` (H, W).  ``conditioning``: keyword arguments of :func:`build_conditioning` (``k``,
    ``use_distance``, ``max_depth``, ``keep_near_outliers``).  ``augmentation=None`` (validation): no flip,
    no dropout, centre crop.
    Raises :class:`SampleError` when the frame has fewer than ``min_points`` points or too little valid GT.
    """
    H, W = int(resolution[0]), int(resolution[1])
    if gt_scale not in GT_SCALES:
        raise ValueError(f"gt_scale must be one of {GT_SCALES}, got {gt_scale!r}")
    H0, W0 = image.shape[:2]
    if depth.shape != (H0, W0):
        raise SampleError(f"{points.name}: depth {depth.shape} and image {(H0, W0)} differ in size")
    if (points.width, points.height) != (W0, H0):
        raise SampleError(f"{points.name}: points are for {points.width}x{points.height}, image is {W0}x{H0}")
    aug = augmentation
    rng = rng if rng is not None else np.random.default_rng(0)
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)

    Hs, Ws, x0, y0 = fit_geometry(H0, W0, H, W, rng, random_crop=bool(aug and aug.random_crop))
    img = _resize_image(image.astype(np.float32), Hs, Ws)[y0:y0 + H, x0:x0 + W]
    dep = _resize_depth(depth, Hs, Ws)[y0:y0 + H, x0:x0 + W]
    pts = _transform_points(points, Ws / W0, Hs / H0, x0, y0, W, H)

    if aug is not None:
        if aug.hflip > 0 and rng.random() < aug.hflip:
            img, dep, pts = hflip(img, dep, pts)
        if aug.point_dropout > 0 and rng.random() < aug.point_dropout:
            pts = drop_points(pts, float(rng.uniform(*aug.point_dropout_range)), rng, aug.min_points)
        img = color_jitter(img, rng, aug.brightness, aug.contrast)

    sparse, valid = pts.rasterize(W, H)
    n_points = int(valid.sum())
    if n_points < min_points:
        raise SampleError(f"{points.name}: {n_points} sparse points at {W}x{H} (< min_points={min_points})")
    gt_valid = dep > 0
    if gt_valid.mean() < min_valid_fraction:
        raise SampleError(f"{points.name}: only {gt_valid.mean():.1%} of the GT depth is valid")
    scale = 1.0
    if gt_scale == "median":
        both = valid & gt_valid
        if both.sum() < min_points:
            raise SampleError(f"{points.name}: {int(both.sum())} points have GT depth; cannot fit the GT scale")
        scale = float(np.median(sparse[both] / dep[both]))
        if not np.isfinite(scale) or scale <= 0:
            raise SampleError(f"{points.name}: invalid GT-to-SfM scale {scale}")
        dep = dep * np.float32(scale)

    ckw = dict(conditioning or {})
    cond = build_conditioning(sparse, valid, on_empty="raise", **ckw)
    norm = cond.normalization
    gt_n = norm.normalize(dep).astype(np.float32)
    gt_n = np.where(gt_valid, gt_n, cond.dense).astype(np.float32)
    return {
        "image": np.ascontiguousarray(img.transpose(2, 0, 1) * 2.0 - 1.0, dtype=np.float32),
        "dense": cond.dense[None].astype(np.float32),
        "distance": cond.distance[None].astype(np.float32),
        "depth": gt_n[None],
        "depth_valid": gt_valid[None],
        "gt_depth": dep[None].astype(np.float32),
        "sparse_depth": sparse[None].astype(np.float32),
        "d_min": np.float32(norm.d_min),
        "d_max": np.float32(norm.d_max),
        "gt_scale": np.float32(scale),
        "num_points": np.int64(n_points),
    }


@dataclass
class FrameDataset:
    """A torch-style dataset of training samples from one :class:`FrameSource` at one resolution.

    Items are addressed as ``dataset[index]`` (seed = ``seed + index``) or ``dataset[(index, seed)]``
    (what :class:`murre.datasets.sampler.MixtureBatchSampler` yields), so every random choice is a
    function of the key.  A frame that cannot give a sample (:class:`SampleError`) is replaced by
    another one chosen deterministically from the key (at most ``max_retries`` times).
    ``frame_stride`` / ``max_frames`` subsample the frame list (e.g. a small fixed validation set).
    """

    source: FrameSource
    resolution: Sequence[int] = (384, 512)
    augmentation: AugmentationConfig | dict | None = None
    conditioning: dict = field(default_factory=dict)
    min_points: int = 8
    min_valid_fraction: float = 0.05
    frame_stride: int = 1
    max_frames: int | None = None
    seed: int = 0
    max_retries: int = 10

    def __post_init__(self):
        if isinstance(self.augmentation, dict):
            self.augmentation = AugmentationConfig(**self.augmentation)
        self.resolution = (int(self.resolution[0]), int(self.resolution[1]))
        self.conditioning = dict(self.conditioning or {})
        self._frames: list[FrameRef] | None = None

    @property
    def frames(self) -> list[FrameRef]:
        if self._frames is None:
            fr = self.source.frames()[:: max(1, int(self.frame_stride))]
            if self.max_frames is not None:
                fr = fr[: int(self.max_frames)]
            self._frames = list(fr)
        return self._frames

    def __len__(self) -> int:
        return len(self.frames)

    def sample(self, index: int, seed: int) -> dict[str, Any]:
        frames = self.frames
        if not frames:
            raise IndexError(f"{self.source.name}: no frames")
        errors = []
        idx = int(index) % len(frames)
        for attempt in range(self.max_retries + 1):
            frame = frames[idx]
            rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, attempt])
            try:
                pts = self.source.load_points(frame)
                if pts is None:
                    raise SampleError(f"{frame.key}: no sparse points (run scripts/prepare_training_data.py)")
                out = make_sample(self.source.load_image(frame), self.source.load_depth(frame), pts,
                                  self.resolution, rng, self.augmentation, self.conditioning,
                                  self.source.gt_scale, self.min_points, self.min_valid_fraction)
                out["dataset"] = self.source.name
                out["name"] = frame.key
                return out
            except SampleError as e:
                errors.append(str(e))
                idx = int(rng.integers(0, len(frames)))
        raise RuntimeError(f"{self.source.name}: {self.max_retries + 1} frames in a row gave no usable sample; "
                           f"last problems: {errors[-3:]}")

    def __getitem__(self, key) -> dict[str, Any]:
        if isinstance(key, (tuple, list)):
            index, seed = key[0], key[1]
        else:
            index, seed = key, self.seed + int(key)
        return self.sample(int(index), int(seed))
