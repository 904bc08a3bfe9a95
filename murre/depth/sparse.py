"""Per-view sparse depth from an SfM reconstruction.

For each registered image, the 3D points *observed in that image* (its own 2D-3D track entries) are
projected with the view's pinhole K and pose; per point we keep the COLMAP-convention pixel position
(u, v), the camera-frame depth z, the point's mean reprojection error and its track length.  Points
behind the camera or outside the image are dropped (never clamped to the border).

Points are stored at native resolution (``OUT/sparse/<name>.npz``) and rasterised on demand at any
resolution: with COLMAP's pixel convention a continuous position scales exactly with an image resize,
``u' = u * W' / W``, and lands in pixel ``floor(u')``; where several points hit one pixel the nearest
(smallest z) wins.
"""
from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from murre.core.atomic import atomic_write
from murre.core.errors import SceneError
from murre.scene import PointTable, View, point_table, views_from_reconstruction

__all__ = ["ViewPoints", "view_points", "all_view_points", "save_view_points", "load_view_points",
           "sparse_path", "rasterize"]


@dataclass
class ViewPoints:
    """Sparse SfM points of one view at its native resolution."""

    name: str
    width: int
    height: int
    u: np.ndarray  # (N,) float64, COLMAP pixel convention (pixel i spans [i, i+1))
    v: np.ndarray
    z: np.ndarray  # camera-frame depth, > 0
    error: np.ndarray  # mean reprojection error of the 3D point (px)
    track: np.ndarray  # track length (number of images observing the point)
    point3D_id: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.u.size)

    def filter(self, max_reprojection_error: float | None = None, min_track_length: int | None = None,
               max_depth: float | None = None) -> "ViewPoints":
        """Keep points with error <= max_reprojection_error and track >= min_track_length (and z <= max_depth)."""
        keep = np.ones(len(self), bool)
        if max_reprojection_error is not None:
            keep &= self.error <= max_reprojection_error
        if min_track_length is not None:
            keep &= self.track >= min_track_length
        if max_depth is not None:
            keep &= self.z <= max_depth
        return self.subset(keep)

    def subset(self, keep: np.ndarray) -> "ViewPoints":
        return ViewPoints(self.name, self.width, self.height, self.u[keep], self.v[keep], self.z[keep],
                          self.error[keep], self.track[keep],
                          None if self.point3D_id is None else self.point3D_id[keep])

    def scaled(self, width: int, height: int) -> "ViewPoints":
        """The same points for the image resized to (width, height): positions scale exactly."""
        sx, sy = width / self.width, height / self.height
        return ViewPoints(self.name, int(width), int(height), self.u * sx, self.v * sy, self.z, self.error,
                          self.track, self.point3D_id)

    def rasterize(self, width: int | None = None, height: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(depth (H, W) float32 with 0 where empty, valid (H, W) bool) at the given resolution."""
        return rasterize(self.u, self.v, self.z, self.width, self.height,
                         width or self.width, height or self.height)


def rasterize(u, v, z, src_w: int, src_h: int, dst_w: int, dst_h: int) -> tuple[np.ndarray, np.ndarray]:
    """Splat points given at (src_w, src_h) onto a (dst_h, dst_w) grid; nearest point wins a pixel."""
    u = np.asarray(u, np.float64) * (dst_w / src_w)
    v = np.asarray(v, np.float64) * (dst_h / src_h)
    z = np.asarray(z, np.float32)
    col = np.floor(u).astype(np.int64)
    row = np.floor(v).astype(np.int64)
    ok = (col >= 0) & (col < dst_w) & (row >= 0) & (row < dst_h) & np.isfinite(z) & (z > 0)
    col, row, z = col[ok], row[ok], z[ok]
    depth = np.zeros((dst_h, dst_w), np.float32)
    valid = np.zeros((dst_h, dst_w), bool)
    if z.size:
        order = np.argsort(-z, kind="stable")  # far first, so the nearest is written last and wins
        flat = row[order] * dst_w + col[order]
        depth.ravel()[flat] = z[order]
        valid.ravel()[flat] = True
    return depth, valid


def view_points(rec, view: View | int, table: PointTable | None = None) -> ViewPoints:
    """Project the points observed in one registered image (SfM visibility: the points whose track holds it).
    ``table``: the reconstruction's :func:`~murre.scene.point_table`, when several views are projected."""
    image_id = view.image_id if isinstance(view, View) else int(view)
    img = rec.images[image_id]
    cam = rec.cameras[img.camera_id]
    t = point_table(rec) if table is None else table
    rows = t.rows_seen_in(image_id)
    W, H = int(cam.width), int(cam.height)
    if rows.size == 0:
        return ViewPoints(img.name, W, H, *(np.zeros(0) for _ in range(4)), np.zeros(0, np.int64),
                          np.zeros(0, np.int64))
    ids, xyz, err, trk = t.ids[rows], t.xyz[rows], t.error[rows], t.track_length[rows]
    T = np.asarray(img.cam_from_world().matrix())
    Xc = xyz @ T[:, :3].T + T[:, 3]
    z = Xc[:, 2]
    front = z > 0
    uv = np.full((len(z), 2), -1.0)
    if front.any():
        uv[front] = np.asarray(cam.img_from_cam(Xc[front]))
    ok = front & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H) & np.isfinite(uv).all(1)
    return ViewPoints(img.name, W, H, uv[ok, 0], uv[ok, 1], z[ok], err[ok], trk[ok], ids[ok])


def all_view_points(rec) -> list[ViewPoints]:
    table = point_table(rec)
    return [view_points(rec, v, table) for v in views_from_reconstruction(rec)]


def sparse_path(work_dir: Path | str, name: str) -> Path:
    """``work_dir/sparse/<name>.npz``; names keep their sub-folders (``a/b.png`` -> ``a/b.png.npz``)."""
    return Path(work_dir) / "sparse" / f"{name}.npz"


def save_view_points(vp: ViewPoints, path: Path | str) -> Path:
    """Atomic write (temporary file + rename), so an interrupted run never leaves a half file."""

    def write(tmp: str) -> None:
        np.savez(tmp, name=np.array(vp.name), size=np.array([vp.width, vp.height]), u=vp.u, v=vp.v,
                 z=vp.z, error=vp.error, track=vp.track,
                 point3D_id=vp.point3D_id if vp.point3D_id is not None else np.zeros(0, np.int64))
    return atomic_write(Path(path), write, suffix=".npz")


def load_view_points(path: Path | str) -> ViewPoints:
    """A view's points as :func:`save_view_points` wrote them; a truncated or foreign file is a
    :class:`SceneError` naming it."""
    try:
        with np.load(path, allow_pickle=False) as f:
            w, h = (int(x) for x in f["size"])
            pid = f["point3D_id"]
            vp = ViewPoints(str(f["name"]), w, h, f["u"], f["v"], f["z"], f["error"], f["track"],
                            pid if pid.size == f["u"].size else None)
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        raise SceneError(f"{path}: cannot read the view's sparse points ({str(e).splitlines()[0] if str(e) else type(e).__name__}); "
                         f"rerun SfM (force=[sfm])") from None
    n = vp.u.size
    if any(a.shape != (n,) for a in (vp.v, vp.z, vp.error, vp.track)):
        raise SceneError(f"{path}: the view's sparse points have arrays of different lengths; rerun SfM (force=[sfm])")
    return vp
