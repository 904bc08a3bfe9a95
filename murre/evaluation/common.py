"""Helpers shared by the benchmark protocols: geometry files, camera files, transforms, face filters.

Camera conventions here are those of the *datasets* (pixel centres at integer coordinates, OpenCV axes),
because the reference evaluation scripts project with them; nothing here touches murre's COLMAP
half-pixel convention except :func:`npz_known_views` (via the importers).
"""
from __future__ import annotations

import os
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from murre.fusion.ply import ply_problem
from murre.scene import SceneError
from murre.scene.importers import decompose_projection, read_matrix_text

__all__ = ["Geometry", "load_geometry", "merge_duplicate_vertices", "save_geometry", "load_points", "apply_transform",
           "similarity_from", "read_npz_cameras", "NpzCameras", "filter_faces", "read_matrix", "read_traj",
           "repo_data_dir", "EvaluationError", "geometry_problem", "check_geometry_file"]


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


def _obj_problem(path: Path) -> str | None:
    """Wavefront OBJ: every ``v`` line holds 3+ numbers, every ``f`` line 3+ vertex references, each to a
    vertex of the file (1-based, or negative: relative to the vertices so far).  A file cut inside a line
    leaves that line short (or, cut inside its last number, without its line end); a face referring past
    the last vertex is one whose vertices were cut off."""
    nv = 0
    with open(path, "rb") as f:
        f.seek(max(0, path.stat().st_size - 64))
        tail = f.read()
    if tail.strip() and not tail.rstrip(b" \t").endswith((b"\n", b"\r")):
        return "truncated: its last line has no end of line (every writer ends the file with one)"
    with open(path, "r", errors="replace") as f:
        for no, line in enumerate(f, 1):
            tok = line.split()
            if not tok:
                continue
            if tok[0] == "v":
                try:
                    if len(tok) < 4:
                        raise ValueError
                    [float(t) for t in tok[1:4]]
                except ValueError:
                    return f"line {no}: a vertex needs 3 numbers, got {' '.join(tok[1:]) or 'none'}: truncated or corrupt"
                nv += 1
            elif tok[0] == "f":
                try:
                    idx = [int(t.split("/")[0]) for t in tok[1:]]
                except ValueError:
                    return f"line {no}: a face needs vertex numbers, got {' '.join(tok[1:])}: corrupt"
                if len(idx) < 3:
                    return f"line {no}: a face needs 3 vertices, got {len(idx)}: truncated or corrupt"
                bad = [i for i in idx if not (1 <= i <= nv or -nv <= i <= -1)]
                if bad:
                    return (f"line {no}: face refers to vertex {bad[0]}, the file has {nv} vertices up to there: "
                            f"truncated or corrupt")
    return None


def _stl_problem(path: Path) -> str | None:
    """STL: a binary file is 84 + 50 x (its triangle count) bytes; an ASCII one ends with ``endsolid``."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(84)
        is_ascii = head.lstrip().startswith(b"solid") and b"facet" in head + f.read(1024)
        if is_ascii:
            f.seek(max(0, size - 1024))
            tail = f.read().rstrip()
            ok = tail.splitlines()[-1].strip().startswith(b"endsolid") if tail else False
            return None if ok else "ASCII STL without its closing endsolid line: truncated"
    if size < 84:
        return f"truncated: {size} bytes, a binary STL has at least 84"
    n = int(np.frombuffer(head, "<u4", 1, 80)[0])
    if size != 84 + 50 * n:
        return (f"{'truncated: ' if size < 84 + 50 * n else ''}its header declares {n} triangles "
                f"({84 + 50 * n} bytes), the file has {size}")
    return None


def geometry_problem(path: Path | str) -> str | None:
    """What is wrong with a mesh / point-cloud file's data (PLY against its header, OBJ face references,
    STL length), or None; other formats are left to their reader."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".ply":
        return ply_problem(path)
    if suffix == ".obj":
        return _obj_problem(path)
    if suffix == ".stl":
        return _stl_problem(path)
    return None


def check_geometry_file(path: Path | str, what: str = "geometry file", error: type[Exception] | None = None) -> Path:
    """``path`` when it exists and its data is whole (:func:`geometry_problem`); else ``error`` (default
    :class:`EvaluationError`) with one line naming the file."""
    error = error or EvaluationError
    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: {what} does not exist")
    try:
        problem = geometry_problem(path)
    except OSError as e:
        raise error(f"{path}: cannot read {what} ({e.strerror or type(e).__name__})") from None
    if problem:
        raise error(f"{path}: {what}: {problem}")
    return path


def load_geometry(path: Path | str, merge_vertices: bool = False, what: str = "reconstruction/ground-truth file") -> Geometry:
    """A mesh (PLY/OBJ/STL/OFF with faces) or a point cloud (PLY/PCD/XYZ...), read with Open3D, after
    :func:`check_geometry_file` (a truncated file is an error naming it, never a smaller surface).

    ``merge_vertices``: apply :func:`merge_duplicate_vertices` to a mesh (what a reference script that
    loads the file with ``trimesh.load`` sees); off, the vertices are the file's, as Open3D reads them.
    """
    import open3d as o3d

    path = check_geometry_file(path, what)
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
    """NICE-SLAM ``traj.txt``: one row-major 4x4 camera-to-world matrix (16 numbers) per line -> (N, 4, 4).

    Every line must hold 16 finite numbers (a NaN pose would silently drop out of the frustum culling) and
    the file at least one pose; each problem names the file and the line."""
    path = Path(path)
    if not path.is_file():
        raise EvaluationError(f"{path}: trajectory file does not exist")
    poses = []
    for no, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        tok = line.split()
        if not tok:
            continue
        if len(tok) != 16:
            raise EvaluationError(f"{path}: line {no}: {len(tok)} numbers, a pose takes 16 (a row-major 4x4 "
                                  f"camera-to-world): truncated or corrupt")
        try:
            T = np.array([float(t) for t in tok], np.float64)
        except ValueError as e:
            raise EvaluationError(f"{path}: line {no}: {str(e).split(': ', 1)[-1]} is not a number") from None
        if not np.isfinite(T).all():
            raise EvaluationError(f"{path}: line {no}: pose {len(poses)} is not finite (NaN or inf)")
        poses.append(T.reshape(4, 4))
    if not poses:
        raise EvaluationError(f"{path}: trajectory holds no pose")
    return np.stack(poses)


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
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: np.asarray(z[k], np.float64) for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise EvaluationError(f"{path}: cannot read camera file ({msg}): truncated or corrupt") from None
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
    for kind, mats in (("world_mat", world), ("scale_mat", scale)):
        for i, M in enumerate(mats):
            if M.shape != (4, 4):
                raise EvaluationError(f"{path}: {kind}_{i} has shape {M.shape}, expected 3x4 or 4x4")
            if not np.isfinite(M).all():
                raise EvaluationError(f"{path}: {kind}_{i} is not finite (NaN or inf)")
    return NpzCameras(world, scale)


def repo_data_dir() -> Path:
    """``data/benchmarks`` of the repository (paper numbers and scene lists)."""

    env = os.environ.get("MURRE_BENCHMARK_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "data" / "benchmarks"
