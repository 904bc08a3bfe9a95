"""Binary PLY writing, atomic (temporary sibling + ``os.replace``) and, for point clouds, streaming:
:class:`PointStreamWriter` appends points chunk by chunk to a temporary body file and writes the header
(which needs the count) at the end, so a point cloud never has to be held in memory."""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from murre.core.atomic import OutputError, atomic_open, ensure_dir, os_error_message

__all__ = ["write_mesh_ply", "write_points_ply", "PointStreamWriter", "read_mesh_ply", "read_points_ply"]

_VERTEX_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4")])


def _vertex_dtype(normals: bool, colors: bool) -> np.dtype:
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    return np.dtype(fields)


def _header(n_vertices: int, normals: bool, colors: bool, n_faces: int | None = None) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0", "comment written by murre", f"element vertex {n_vertices}",
             "property float x", "property float y", "property float z"]
    if normals:
        lines += ["property float nx", "property float ny", "property float nz"]
    if colors:
        lines += ["property uchar red", "property uchar green", "property uchar blue"]
    if n_faces is not None:
        lines += [f"element face {n_faces}", "property list uchar int vertex_indices"]
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def _to_u8(colors: np.ndarray) -> np.ndarray:
    c = np.asarray(colors)
    if c.dtype != np.uint8:
        c = np.clip(np.asarray(c, np.float64) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return c


def _vertex_records(points, normals=None, colors=None) -> np.ndarray:
    P = np.asarray(points, np.float32).reshape(-1, 3)
    rec = np.empty(len(P), _vertex_dtype(normals is not None, colors is not None))
    rec["x"], rec["y"], rec["z"] = P[:, 0], P[:, 1], P[:, 2]
    if normals is not None:
        N = np.asarray(normals, np.float32).reshape(-1, 3)
        rec["nx"], rec["ny"], rec["nz"] = N[:, 0], N[:, 1], N[:, 2]
    if colors is not None:
        C = _to_u8(colors).reshape(-1, 3)
        rec["red"], rec["green"], rec["blue"] = C[:, 0], C[:, 1], C[:, 2]
    return rec


def write_mesh_ply(path: Path | str, vertices, triangles, colors=None, normals=None) -> Path:
    """Binary PLY triangle mesh (colors: (V, 3) uint8 or float in [0, 1])."""
    path = Path(path)
    V = _vertex_records(vertices, normals, colors)
    F = np.asarray(triangles, np.int32).reshape(-1, 3)
    faces = np.empty(len(F), np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
    faces["n"] = 3
    faces["i"] = F
    with atomic_open(path, "wb") as f:
        f.write(_header(len(V), normals is not None, colors is not None, len(F)))
        f.write(V.tobytes())
        f.write(faces.tobytes())
    return path


def write_points_ply(path: Path | str, points, colors=None, normals=None) -> Path:
    with PointStreamWriter(path, colors=colors is not None, normals=normals is not None) as w:
        w.add(points, colors, normals)
    return Path(path)


class PointStreamWriter:
    """Append points (and colours / normals) chunk by chunk; ``close()`` writes the PLY atomically.

    Used as a context manager: on an exception nothing is written and the temporary files are removed.
    """

    def __init__(self, path: Path | str, colors: bool = True, normals: bool = False):
        self.path = Path(path)
        self.colors, self.normals = colors, normals
        self.count = 0
        ensure_dir(self.path.parent)
        try:
            fd, self._body = tempfile.mkstemp(prefix=f".tmp_{self.path.name}.", suffix=".body", dir=self.path.parent)
        except OSError as e:
            raise OutputError(os_error_message(e, self.path, "cannot write")) from None
        self._f = os.fdopen(fd, "wb")

    def add(self, points, colors=None, normals=None) -> None:
        P = np.asarray(points).reshape(-1, 3)
        if len(P) == 0:
            return
        if self.colors and colors is None:
            raise ValueError("this writer stores colours: pass colors")
        if self.normals and normals is None:
            raise ValueError("this writer stores normals: pass normals")
        rec = _vertex_records(P, normals if self.normals else None, colors if self.colors else None)
        try:
            self._f.write(rec.tobytes())
        except OSError as e:
            raise OutputError(os_error_message(e, self.path, "cannot write")) from None
        self.count += len(P)

    def close(self) -> Path:
        try:
            try:
                self._f.close()
            except OSError as e:
                raise OutputError(os_error_message(e, self.path, "cannot write")) from None
            with atomic_open(self.path, "wb") as f:
                f.write(_header(self.count, self.normals, self.colors))
                with open(self._body, "rb") as b:
                    shutil.copyfileobj(b, f, 1 << 22)
        finally:
            if os.path.exists(self._body):
                os.unlink(self._body)
        return self.path

    def abort(self) -> None:
        if not self._f.closed:
            try:
                self._f.close()
            except OSError:  # e.g. the disk is full: the body is discarded anyway
                pass
        if os.path.exists(self._body):
            os.unlink(self._body)

    def __enter__(self) -> "PointStreamWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def read_mesh_ply(path: Path | str):
    """(vertices (V, 3), triangles (F, 3), colors (V, 3) float in [0, 1] or None) via Open3D."""
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(str(path))
    V = np.asarray(m.vertices)
    C = np.asarray(m.vertex_colors) if m.has_vertex_colors() else None
    return V, np.asarray(m.triangles), C


def read_points_ply(path: Path | str):
    """(points (N, 3), colors (N, 3) float in [0, 1] or None) via Open3D."""
    import open3d as o3d

    pc = o3d.io.read_point_cloud(str(path))
    return np.asarray(pc.points), (np.asarray(pc.colors) if pc.has_colors() else None)
