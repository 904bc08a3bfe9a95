"""Posed depth views for fusion, read one at a time (streaming), and scene bounds from the SfM points.

A :class:`FusionView` is a pinhole camera (``K`` in COLMAP's pixel convention at the camera's own size,
``cam_from_world`` 3x4) plus paths: the depth map (``WORK/depth/<name>.npy``, any resolution: K is
rescaled to it), optional uncertainty and the image used for colours.  Nothing is kept in memory between
views; every reader validates what it reads and names the file when it is unusable.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from murre.depth.predict import depth_files, is_finished
from murre.scene import SceneError, invert_pose, views_from_reconstruction
from murre.scene.images import read_rgb
from murre.sfm import load_sfm

__all__ = ["FusionView", "fusion_views", "scene_bounds", "Bounds", "read_depth_file", "default_depth_max"]


def read_depth_file(path: Path | str, log: Callable[[str], None] | None = None, what: str = "depth map") -> np.ndarray:
    """A float32 (H, W) depth map with every non-finite or non-positive value set to 0 (= no depth).

    Raises :class:`SceneError` naming the file when it is unreadable or not 2-D.  Non-finite values are
    reported through ``log`` (one line naming the file).
    """
    path = Path(path)
    try:
        d = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise SceneError(f"{path}: {what} does not exist") from None
    except (ValueError, OSError, EOFError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise SceneError(f"{path}: cannot read {what} ({msg}); delete it or rerun the depth stage") from None
    if d.ndim == 3 and d.shape[-1] == 1:
        d = d[..., 0]
    if d.ndim != 2 or not np.issubdtype(d.dtype, np.number):
        raise SceneError(f"{path}: {what} must be a 2-D numeric array, got shape {d.shape} dtype {d.dtype}")
    d = d.astype(np.float32, copy=False)
    bad = ~np.isfinite(d)
    if bad.any():
        if log is not None:
            log(f"warning: {path}: {int(bad.sum())} non-finite value(s) (NaN/inf) treated as missing depth")
        d = np.where(bad, 0.0, d).astype(np.float32)
    return np.where(d > 0, d, 0.0).astype(np.float32)


@dataclass
class FusionView:
    name: str
    width: int
    height: int
    K: np.ndarray  # 3x3, COLMAP pixel convention, for (width, height)
    cam_from_world: np.ndarray  # 3x4
    depth_path: Path
    image_path: Path | None = None
    uncertainty_path: Path | None = None
    max_resolution: int = 0  # depth (and uncertainty) maps with a longer side above this are read downscaled

    @property
    def depth_size(self) -> tuple[int, int]:
        """(width, height) of the depth file (its header only)."""
        try:
            shape = np.load(self.depth_path, mmap_mode="r", allow_pickle=False).shape
        except (OSError, ValueError) as e:
            raise SceneError(f"{self.depth_path}: cannot read depth map ({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
        return int(shape[1]), int(shape[0])

    def capped_size(self, shape: tuple[int, int] | None = None) -> tuple[int, int] | None:
        """(w, h) the maps are read at when ``max_resolution`` caps them (None: read as they are).
        ``shape``: the map's (H, W) when already known."""
        w, h = (shape[1], shape[0]) if shape is not None else self.depth_size
        if not self.max_resolution or max(w, h) <= self.max_resolution:
            return None
        s = self.max_resolution / max(w, h)
        return max(1, int(round(w * s))), max(1, int(round(h * s)))

    def _cap(self, d: np.ndarray) -> np.ndarray:
        """Nearest-neighbour downscale to :meth:`capped_size` (the pixel whose centre is nearest each new
        pixel's centre: no depth is invented across discontinuities); K follows via :meth:`K_at`."""
        size = self.capped_size(d.shape)
        if size is None:
            return d
        w2, h2 = size
        h, w = d.shape
        rows = np.minimum(((np.arange(h2) + 0.5) * h / h2).astype(np.int64), h - 1)
        cols = np.minimum(((np.arange(w2) + 0.5) * w / w2).astype(np.int64), w - 1)
        return np.ascontiguousarray(d[rows[:, None], cols[None, :]])

    @property
    def center(self) -> np.ndarray:
        return invert_pose(self.cam_from_world)[:, 3]

    @property
    def extrinsic4(self) -> np.ndarray:
        T = np.eye(4)
        T[:3] = self.cam_from_world
        return T

    def K_at(self, width: int, height: int) -> np.ndarray:
        """K for an image of (width, height) covering the same field of view (COLMAP convention scales exactly)."""
        K = np.array(self.K, dtype=np.float64, copy=True)
        K[0] *= width / self.width
        K[1] *= height / self.height
        K[2] = [0, 0, 1]
        return K

    def load_depth(self, log: Callable[[str], None] | None = None) -> np.ndarray:
        return self._cap(read_depth_file(self.depth_path, log))

    def load_uncertainty(self, shape: tuple[int, int], log: Callable[[str], None] | None = None) -> np.ndarray | None:
        if self.uncertainty_path is None or not Path(self.uncertainty_path).is_file():
            return None
        u = self._cap(read_depth_file(self.uncertainty_path, log, what="uncertainty map"))
        if u.shape != shape:
            raise SceneError(f"{self.uncertainty_path}: uncertainty map is {u.shape[1]}x{u.shape[0]} but its depth map "
                             f"is {shape[1]}x{shape[0]}")
        return u

    def colors_at(self, rows: np.ndarray, cols: np.ndarray, width: int, height: int) -> np.ndarray | None:
        """RGB float32 in [0, 1] of the pixels (rows, cols) of the image at (width, height), or None when there
        is no image.  8-bit colour images are resized as 8 bits (``INTER_AREA``) and only the pixels asked for
        are converted: :meth:`load_color` up to rounding, at a fraction of its cost on large images."""
        if self.image_path is None:
            return None
        return _colors_at(self, rows, cols, width, height)

    def load_color(self, width: int, height: int) -> np.ndarray | None:
        """RGB float32 in [0, 1] at (width, height), or None when there is no image."""
        if self.image_path is None:
            return None
        import cv2

        try:
            rgb = read_rgb(self.image_path)
        except ValueError as e:
            raise SceneError(str(e)) from None
        if rgb.shape[:2] != (height, width):
            rgb = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)
        return rgb


def _colors_at(view: "FusionView", rows: np.ndarray, cols: np.ndarray, width: int, height: int) -> np.ndarray | None:
    import cv2

    img = cv2.imread(str(view.image_path), cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        color = view.load_color(width, height)  # other formats: read_rgb's rules (and its errors)
        return None if color is None else color[rows, cols]
    if img.shape[:2] != (height, width):
        img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
    return img[rows, cols, ::-1].astype(np.float32) / np.float32(255.0)


def fusion_views(work_dir: Path | str, names: Sequence[str] | None = None, log: Callable[[str], None] = print,
                 require_all: bool = False, max_resolution: int = 0) -> list[FusionView]:
    """The registered views of the SfM model in ``work_dir`` that have a finished depth map.

    Views without depth are left out with one log line (or raise with ``require_all``).
    ``max_resolution``: see :attr:`FusionView.max_resolution`.
    """

    res = load_sfm(work_dir)
    views = views_from_reconstruction(res.reconstruction)
    if names is not None:
        wanted = set(names)
        views = [v for v in views if v.name in wanted]
    out, missing = [], []
    for v in views:
        f = depth_files(work_dir, v.name)
        if not is_finished(work_dir, v.name):
            missing.append(v.name)
            continue
        out.append(FusionView(name=v.name, width=v.width, height=v.height, K=v.K, cam_from_world=v.cam_from_world,
                              depth_path=f.depth, image_path=Path(res.image_dir) / v.name,
                              uncertainty_path=f.uncertainty if f.uncertainty.is_file() else None,
                              max_resolution=int(max_resolution or 0)))
    if missing:
        msg = (f"{len(missing)} of {len(views)} registered view(s) have no depth map in {Path(work_dir) / 'depth'} "
               f"(e.g. {missing[0]!r})")
        if require_all:
            raise SceneError(msg)
        log(f"warning: {msg}; fusing the others")
    if not out:
        raise SceneError(f"{Path(work_dir) / 'depth'}: no depth maps to fuse (run the depth stage first)")
    return out


@dataclass(frozen=True)
class Bounds:
    lo: np.ndarray
    hi: np.ndarray

    @property
    def diagonal(self) -> float:
        return float(np.linalg.norm(self.hi - self.lo))

    @property
    def center(self) -> np.ndarray:
        return 0.5 * (self.lo + self.hi)


def scene_bounds(points: np.ndarray, percentile: float = 1.0, margin: float = 0.05) -> Bounds:
    """Robust axis-aligned bounds of (N, 3) points: per-axis [P, 100-P] percentiles, grown by ``margin``
    of the diagonal on each side."""
    X = np.asarray(points, np.float64).reshape(-1, 3)
    X = X[np.isfinite(X).all(1)]
    if len(X) == 0:
        raise SceneError("no 3D points to derive the scene's extent from")
    lo, hi = np.percentile(X, [percentile, 100 - percentile], axis=0)
    diag = max(float(np.linalg.norm(hi - lo)), 1e-9)
    return Bounds(lo - margin * diag, hi + margin * diag)


def default_depth_max(views: Sequence[FusionView], bounds: Bounds, factor: float = 1.0) -> float:
    """The fusions' default depth cut-off: ``factor`` x the farthest any view has to see into the scene, the
    larger of the scene's diagonal and (over the views) the camera's distance to the bounds' centre plus half the
    diagonal (the far side of the scene's bounding sphere).

    Cameras inside the bounds (a room, a street) give the diagonal; cameras around a small object, farther from it
    than its own size, give their distance to its far side, so the object's depth is not cut."""
    diag = bounds.diagonal
    reach = max((float(np.linalg.norm(np.asarray(v.center) - bounds.center)) for v in views), default=0.0) + 0.5 * diag
    return float(factor) * max(diag, reach)


def sfm_points(work_dir: Path | str) -> np.ndarray:
    """The 3D points of the SfM model in ``work_dir`` (N, 3)."""

    rec = load_sfm(work_dir).reconstruction
    if rec.num_points3D() == 0:
        return np.zeros((0, 3))
    return np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64)
