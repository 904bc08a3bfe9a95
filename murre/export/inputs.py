"""What an export reads from a work folder, checked the way ``reconstruct`` checks its stages' outputs.

* Views: the registered views of the SfM model with a finished depth map.  Each depth map is compared with
  the record its sidecar (``depth/<name>.json``) kept when the depth stage wrote it (size, then SHA-256 when
  the mtime moved): an edited, replaced or truncated map is refused, never exported.
* Points: ``mesh.ply`` / ``points.ply`` are compared with the fusion stage's record in ``run.json`` when
  there is one, and a binary PLY shorter than its header says is refused as truncated (Open3D reads such a
  file as an empty or partial one without a word).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from murre.core.atomic import read_json, record_matches
from murre.depth.predict import depth_files
from murre.export.frames import MetricTransform
from murre.export.options import ExportError, ExportOptions
from murre.fusion.ply import read_mesh_ply, read_points_ply
from murre.fusion.views import fusion_views, read_depth_file
from murre.sfm import load_sfm

__all__ = ["ExportView", "export_views", "file_stems", "sample_surface", "load_export_points", "check_ply",
           "check_fusion_record"]


@dataclass
class ExportView:
    name: str
    width: int
    height: int
    K: np.ndarray  # 3x3, COLMAP pixel convention, at (width, height): the undistorted SfM camera
    cam_from_world: np.ndarray  # 3x4 in the export frame
    image_path: Path
    depth_path: Path
    depth_scale: float = 1.0  # export-frame units per SfM unit

    def load_depth(self) -> np.ndarray:
        """float32 (height, width) z-depth in the export frame's units, 0 = none."""
        import cv2

        d = read_depth_file(self.depth_path)
        if d.shape != (self.height, self.width):
            d = cv2.resize(d, (self.width, self.height), interpolation=cv2.INTER_NEAREST)
        return (d * np.float32(self.depth_scale)).astype(np.float32)


def _check_depth_record(work: Path, name: str) -> None:
    f = depth_files(work, name)
    meta = read_json(f.meta)
    rec = ((meta or {}).get("files") or {}).get("depth") if isinstance(meta, dict) else None
    if rec is not None and not record_matches(f.depth, rec):
        raise ExportError(f"{f.depth}: not the depth map the depth stage wrote (edited, replaced or truncated "
                          f"since); rerun the depth stage (force=[depth]) before exporting")


def export_views(work_dir: Path | str, transform: MetricTransform | None = None,
                 log: Callable[[str], None] = print) -> list[ExportView]:
    """The registered views with a finished, unchanged depth map, in the SfM frame or (``transform``) the
    metric one."""
    work = Path(work_dir)
    out = []
    for v in fusion_views(work, log=log):
        _check_depth_record(work, v.name)
        T = np.asarray(v.cam_from_world, np.float64)
        if transform is not None:
            T = transform.cam_from_world(T)
        out.append(ExportView(v.name, int(v.width), int(v.height), np.asarray(v.K, np.float64), T,
                              Path(v.image_path), Path(v.depth_path),
                              transform.scale if transform is not None else 1.0))
    return out


def file_stems(names: Sequence[str]) -> dict[str, str]:
    """Image name -> name without its extension (sub-folders kept); two images with one stem are an error."""
    out, seen = {}, {}
    for n in names:
        s = Path(n).with_suffix("").as_posix()
        if s in seen:
            raise ExportError(f"images {seen[s]!r} and {n!r} have the same stem: their depth files would collide")
        seen[s] = n
        out[n] = s
    return out


# ------------------------------------------------------------------------------------------ PLY checks
_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
              "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


def check_ply(path: Path) -> None:
    """Refuse a binary PLY whose body is shorter than its header announces (a truncated file).  Fixed-size
    elements are counted exactly; a face list counts as triangles (``n`` + 3 indices), which is what a
    triangle mesh holds; ASCII PLYs and other list elements are not checked."""
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 16)
    except OSError as e:
        raise ExportError(f"{path}: cannot read ({e.strerror or e})") from None
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise ExportError(f"{path}: not a PLY file (no 'ply' ... 'end_header' header)")
    nl = head.find(b"\n", end)
    body_start = nl + 1 if nl >= 0 else len(head)
    lines = head[:end].decode("ascii", "replace").splitlines()
    if not any(ln.startswith("format binary") for ln in lines):
        return
    need, element, count, size = 0, None, 0, 0

    def close():
        return count * size if element is not None and size >= 0 else 0

    for ln in lines:
        w = ln.split()
        if not w:
            continue
        if w[0] == "element" and len(w) == 3:
            need += close()
            element, size = w[1], 0
            try:
                count = int(w[2])
            except ValueError:
                raise ExportError(f"{path}: bad PLY header line {ln!r}") from None
        elif w[0] == "property" and element is not None and size >= 0:
            if w[1] == "list" and len(w) == 5 and w[2] in _PLY_SIZES and w[3] in _PLY_SIZES and element == "face":
                size += _PLY_SIZES[w[2]] + 3 * _PLY_SIZES[w[3]]
            elif len(w) == 3 and w[1] in _PLY_SIZES:
                size += _PLY_SIZES[w[1]]
            else:
                size = -1  # a list of unknown length: this element's size is not known
    need += close()
    have = Path(path).stat().st_size - body_start
    if have < need:
        raise ExportError(f"{path}: truncated PLY ({have} bytes after the header, the header announces {need}); "
                          f"rerun the fusion stage (force=[fusion])")


def check_fusion_record(work: Path, path: Path) -> None:
    """Refuse ``path`` (mesh.ply / points.ply) when ``run.json``'s fusion record says another file was written."""
    state = read_json(work / "run.json")
    if not isinstance(state, dict):
        return
    rec = (((state.get("stages") or {}).get("fusion") or {}).get("outputs") or {}).get(path.name)
    if rec is not None and not record_matches(path, rec):
        raise ExportError(f"{path}: not the file the fusion stage wrote (edited, replaced or truncated since); "
                          f"rerun the fusion stage (force=[fusion]) or export other points (points=sfm)")


# ------------------------------------------------------------------------------------------ points
def sample_surface(V: np.ndarray, F: np.ndarray, colors: np.ndarray | None, n: int, seed: int = 0
                   ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """``n`` points uniformly on a mesh's surface (area-weighted, seeded): (points, colours interpolated
    from the vertex colours in [0, 1] or None, unit face normals)."""
    V, F = np.asarray(V, np.float64), np.asarray(F, np.int64)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    cr = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cr, axis=1)
    if not area.sum() > 0:
        raise ExportError("the mesh has no surface area to sample points on")
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(F), size=n, p=area / area.sum())
    s, r2 = np.sqrt(rng.random(n)), rng.random(n)
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    P = w[:, :1] * a[tri] + w[:, 1:2] * b[tri] + w[:, 2:] * c[tri]
    C = None
    if colors is not None and len(colors) == len(V):
        Cv = np.asarray(colors, np.float64)
        C = w[:, :1] * Cv[F[tri, 0]] + w[:, 1:2] * Cv[F[tri, 1]] + w[:, 2:] * Cv[F[tri, 2]]
    N = cr[tri] / np.maximum(np.linalg.norm(cr[tri], axis=1, keepdims=True), 1e-30)
    return P, C, N


def _u8(C: np.ndarray | None, n: int) -> np.ndarray:
    if C is None:
        return np.full((n, 3), 128, np.uint8)
    C = np.asarray(C)
    if C.dtype == np.uint8:
        return C
    return np.clip(np.asarray(C, np.float64) * 255.0 + 0.5, 0, 255).astype(np.uint8)


def load_export_points(work_dir: Path | str, options: ExportOptions, log: Callable[[str], None] = print
                       ) -> tuple[np.ndarray, np.ndarray, str, np.ndarray | None]:
    """(points (N, 3) in the SfM frame, colours (N, 3) uint8, source, unit normals (N, 3) or None) from the fused mesh, the fused point
    cloud or the SfM points (``options.points``; auto: the first that exists).  A mesh or point cloud that
    exists but is truncated or not the file fusion wrote is refused, not skipped."""
    work = Path(work_dir)
    order = {"auto": ("mesh", "points", "sfm")}.get(options.points, (options.points,))
    rng = np.random.default_rng(options.seed)
    for src in order:
        path = work / f"{src}.ply"
        if src in ("mesh", "points") and path.is_file():
            check_ply(path)
            check_fusion_record(work, path)
        if src == "mesh" and path.is_file():
            V, F, C = read_mesh_ply(path)
            if len(F) == 0:
                if options.points == "mesh":
                    raise ExportError(f"{path}: the fused mesh has no triangles")
                log(f"[export] {path} has no triangles: exporting the next source (points.ply or the SfM points)")
                continue
            P, Cs, N = sample_surface(V, F, C, options.num_points, options.seed)
            return P, _u8(Cs, len(P)), "mesh", N
        if src == "points" and path.is_file():
            P, C = read_points_ply(path)
            if len(P) == 0:
                if options.points == "points":
                    raise ExportError(f"{path}: the fused point cloud is empty")
                log(f"[export] {path} has no points: exporting the SfM points")
                continue
            keep = np.sort(rng.choice(len(P), options.num_points, replace=False)) if len(P) > options.num_points else slice(None)
            P = np.asarray(P)[keep]
            return P, _u8(None if C is None else np.asarray(C)[keep], len(P)), "points", None
        if src == "sfm":
            rec = load_sfm(work).reconstruction
            pts = list(rec.points3D.values())
            if not pts:
                continue
            P = np.array([p.xyz for p in pts], np.float64)
            C = np.array([p.color for p in pts], np.uint8)
            if len(P) > options.num_points:
                keep = np.sort(rng.choice(len(P), options.num_points, replace=False))
                P, C = P[keep], C[keep]
            return P, C, "sfm", None
    wanted = "mesh.ply, points.ply or SfM points" if options.points == "auto" else f"{options.points} points"
    raise ExportError(f"{work}: no {wanted} to export (run the fusion stage first)")
