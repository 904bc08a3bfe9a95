"""Helpers shared by the benchmark protocols: geometry files, camera files, transforms, face filters.

Camera conventions here are those of the *datasets* (pixel centres at integer coordinates, OpenCV axes),
because the reference evaluation scripts project with them; nothing here touches murre's COLMAP
half-pixel convention except :func:`npz_known_views` (via the importers).
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from murre.scene import SceneError
from murre.scene.importers import decompose_projection, read_matrix_text

__all__ = ["Geometry", "load_geometry", "merge_duplicate_vertices", "save_geometry", "load_points", "apply_transform",
           "similarity_from", "read_npz_cameras", "NpzCameras", "filter_faces", "read_matrix", "read_traj",
           "repo_data_dir", "EvaluationError"]


class EvaluationError(RuntimeError):
    """Missing or malformed benchmark input; the message names the file."""


@dataclass
class Geometry:
    """Vertices (N, 3) float64 and triangles (F, 3) int64, or ``faces=None`` for a point cloud."""

    vertices: np.ndarray
    faces: np.ndarray | None = None

    @property
    def is_mesh(self) -> bool:
        return self.faces is not None and len(self.faces) > 0

    def transformed(self, T: np.ndarray) -> "Geometry":
        return Geometry(apply_transform(self.vertices, T), None if self.faces is None else self.faces.copy())


def merge_duplicate_vertices(geom: Geometry) -> Geometry:
    """The vertex clean-up ``trimesh.load`` applies by default (``process=True``), which the DTU and
    MonoSDF-ScanNet reference scripts rely on: vertices at the same position (to 1e-8) become one,
    vertices no face uses are dropped, vertices/faces with non-finite coordinates go.  Point clouds are
    returned unchanged (the references read them with Open3D, as they are)."""
    if not geom.is_mesh:
        return geom
    import trimesh

    m = trimesh.Trimesh(np.asarray(geom.vertices, np.float64), np.asarray(geom.faces, np.int64), process=True)
    return Geometry(np.asarray(m.vertices, np.float64).copy(), np.asarray(m.faces, np.int64).copy())


def load_geometry(path: Path | str, merge_vertices: bool = False) -> Geometry:
    """A mesh (PLY/OBJ/STL/OFF with faces) or a point cloud (PLY/PCD/XYZ...), read with Open3D.

    ``merge_vertices``: apply :func:`merge_duplicate_vertices` to a mesh (what a reference script that
    loads the file with ``trimesh.load`` sees); off, the vertices are the file's, as Open3D reads them.
    """
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise EvaluationError(f"{path}: reconstruction/ground-truth file does not exist")
    level = o3d.utility.get_verbosity_level()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)  # "mesh appears to be a point cloud"
    try:
        mesh = o3d.io.read_triangle_mesh(str(path))
    finally:
        o3d.utility.set_verbosity_level(level)
    if len(mesh.triangles) > 0:
        geom = Geometry(np.asarray(mesh.vertices, np.float64).copy(), np.asarray(mesh.triangles, np.int64).copy())
        return merge_duplicate_vertices(geom) if merge_vertices else geom
    pcd = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(pcd.points, np.float64)
    if len(pts) == 0 and len(mesh.vertices) > 0:
        pts = np.asarray(mesh.vertices, np.float64)
    if len(pts) == 0:
        raise EvaluationError(f"{path}: no vertices or points could be read")
    return Geometry(pts.copy(), None)


def load_points(path: Path | str) -> np.ndarray:
    """Vertices/points of a geometry file (faces ignored)."""
    return load_geometry(path).vertices


def save_geometry(path: Path | str, geom: Geometry) -> Path:
    import open3d as o3d

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if geom.is_mesh:
        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(geom.vertices),
                                      o3d.utility.Vector3iVector(np.asarray(geom.faces, np.int32)))
        ok = o3d.io.write_triangle_mesh(str(path), m)
    else:
        p = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(geom.vertices))
        ok = o3d.io.write_point_cloud(str(path), p)
    if not ok:
        raise EvaluationError(f"{path}: cannot write geometry")
    return path


def apply_transform(X: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``X (N,3) -> X @ T[:3,:3]^T + T[:3,3]`` for a 3x4/4x4 affine transform."""
    T = np.asarray(T, np.float64)
    X = np.asarray(X, np.float64).reshape(-1, 3)
    return X @ T[:3, :3].T + T[:3, 3]


def similarity_from(scale: float, offset) -> np.ndarray:
    """4x4 ``x -> scale * x + offset``."""
    T = np.eye(4)
    T[:3, :3] *= float(scale)
    T[:3, 3] = np.asarray(offset, np.float64)
    return T


def filter_faces(faces: np.ndarray, keep_vertex: np.ndarray, mode: str = "all") -> np.ndarray:
    """Faces whose vertices are kept: ``mode="all"`` (every vertex) or ``"any"`` (at least one)."""
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    k = np.asarray(keep_vertex, bool)[faces]
    if mode == "all":
        return faces[k.all(1)]
    if mode == "any":
        return faces[k.any(1)]
    raise ValueError(f"mode must be 'all' or 'any', got {mode!r}")


def compact(geom: Geometry, keep_vertex: np.ndarray) -> Geometry:
    """Drop the vertices not kept (and every face using one); re-index the faces."""
    keep_vertex = np.asarray(keep_vertex, bool)
    V = geom.vertices[keep_vertex]
    if geom.faces is None:
        return Geometry(V, None)
    F = filter_faces(geom.faces, keep_vertex, "all")
    remap = np.full(len(keep_vertex), -1, np.int64)
    remap[keep_vertex] = np.arange(int(keep_vertex.sum()))
    return Geometry(V, remap[F])


def read_matrix(path: Path | str, shape: tuple[int, int], what: str = "matrix") -> np.ndarray:
    try:
        return read_matrix_text(path, shape, what)
    except SceneError as e:
        raise EvaluationError(str(e)) from None


def read_traj(path: Path | str) -> np.ndarray:
    """NICE-SLAM ``traj.txt``: one row-major 4x4 camera-to-world matrix (16 numbers) per line -> (N, 4, 4)."""
    path = Path(path)
    if not path.is_file():
        raise EvaluationError(f"{path}: trajectory file does not exist")
    rows = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    try:
        M = np.array([[float(t) for t in r] for r in rows], np.float64)
    except ValueError:
        raise EvaluationError(f"{path}: cannot parse the trajectory (16 numbers per line expected)") from None
    if M.ndim != 2 or M.shape[1] != 16:
        raise EvaluationError(f"{path}: expected 16 numbers per line, got shape {M.shape}")
    return M.reshape(-1, 4, 4)


@dataclass
class NpzCameras:
    """IDR/MonoSDF ``cameras.npz``: ``world_mats[i]`` (4x4, world -> pixels) and ``scale_mats[i]``
    (4x4, normalised -> world; identity when the file has none)."""

    world_mats: list[np.ndarray]
    scale_mats: list[np.ndarray]

    def __len__(self) -> int:
        return len(self.world_mats)

    @property
    def scale_mat(self) -> np.ndarray:
        """``scale_mat_0``: what the reference scripts use to map a normalised mesh to world."""
        return self.scale_mats[0]

    def projection(self, i: int, normalized: bool) -> np.ndarray:
        """3x4 P of camera i for points in normalised (``P = world_mat @ scale_mat``) or world coordinates."""
        W = self.world_mats[i]
        return (W @ self.scale_mats[i])[:3, :4] if normalized else W[:3, :4]

    def camera(self, i: int, normalized: bool) -> tuple[np.ndarray, np.ndarray]:
        """(K 3x3 with K[2,2]=1, integer pixel centres; world-to-camera 3x4) of camera i."""

        K, R, t = decompose_projection(self.projection(i, normalized))
        return K, np.concatenate([R, t[:, None]], 1)


def read_npz_cameras(path: Path | str) -> NpzCameras:
    path = Path(path)
    if not path.is_file():
        raise EvaluationError(f"{path}: camera file does not exist")
    with np.load(path, allow_pickle=False) as z:
        data = {k: np.asarray(z[k], np.float64) for k in z.files}
    idx = sorted(int(m.group(1)) for k in data if (m := re.match(r"^world_mat_(\d+)$", k)))
    if not idx or idx != list(range(len(idx))):
        raise EvaluationError(f"{path}: world_mat_<i> must be numbered 0..N-1")

    def full(M):
        M = np.asarray(M, np.float64)
        if M.shape == (3, 4):
            M = np.vstack([M, [0, 0, 0, 1.0]])
        return M

    world = [full(data[f"world_mat_{i}"]) for i in idx]
    scale = [full(data.get(f"scale_mat_{i}", data.get("scale_mat_0", np.eye(4)))) for i in idx]
    return NpzCameras(world, scale)


def repo_data_dir() -> Path:
    """``data/benchmarks`` of the repository (paper numbers and scene lists)."""

    env = os.environ.get("MURRE_BENCHMARK_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "data" / "benchmarks"
