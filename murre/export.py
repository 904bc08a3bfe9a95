"""Exports of a reconstruction (a work folder) into the formats of the tools used next: nerfstudio
(NeRF / splatfacto), COLMAP (gsplat, 3DGS, OpenMVS via its COLMAP importer) and plain depth maps.

``export(work_dir, fmt, out_dir, options)``; ``scripts/export.py WORK_DIR --format nerfstudio|colmap|depth``.

What is read from the work folder (see ``murre.reconstruct``): the SfM model (``sfm/model``, pinhole,
with its undistorted images), the depth maps ``depth/<name>.npy`` (z-depth along the camera's optical
axis, SfM units), the fused ``mesh.ply`` / ``points.ply`` and, for metric output, the similarity into the
ground-truth frame that the evaluation stage wrote to ``metrics.json`` (``alignment``).

Frames.  ``frame="sfm"`` (default) keeps the SfM world frame and units: poses, points and depth stay
consistent with each other and with ``mesh.ply``.  ``frame="metric"`` applies the metric transform
``x_m = s R x + t`` (the GT similarity times ``gt_unit_m`` metres per GT unit, or a given
``metric_scale``) to poses, points and depth alike.

Conventions written:

* nerfstudio ``transforms.json``: ``transform_matrix`` is camera-to-world with OpenGL/Blender camera
  axes (+X right, +Y up, +Z backwards), i.e. the OpenCV camera-to-world with its Y and Z columns
  negated; intrinsics ``fl_x fl_y cx cy w h`` (COLMAP pixel convention, which is nerfstudio's: the centre
  of pixel (i, j) is at (i + 0.5, j + 0.5)) at the top when every view shares them, else per frame;
  ``depth_file_path`` per frame (float32 ``.npy`` z-depth in world units, so ``depth_unit_scale_factor``
  is 1.0); ``ply_file_path`` (points sampled on the fused mesh, with colours, for splatfacto's
  initialisation); ``applied_transform`` the identity (the world frame is the SfM's, not re-oriented).
* COLMAP: ``sparse/0`` (cameras, rigs, frames, images, points3D; written by pycolmap) with ``images/``
  beside it, which is the layout gsplat's ``examples/datasets/colmap.py`` ``Parser(data_dir)`` reads,
  and ``depths/<image stem>.npy`` (float32) + ``.png`` (uint16 x ``depths/depth_scale.json`` scale)
  beside them.  Each 3D point's track lists the views whose depth map agrees with it (so gsplat's
  sparse-depth loss, which projects every image's track points, works on the exported model).
* depth: ``sfm/<stem>.npy`` + ``sfm/<stem>.png`` (+ ``sfm/depth_scale.json``) and, when a metric
  transform is known, ``metres/`` likewise (PNG in millimetres when the depth fits, 0 = no depth).

Every export is written into a temporary sibling folder and renamed into place: an interrupted export
leaves no half-written output folder.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

import murre
from murre.core.errors import UsageError
from murre.evaluation.scene import Similarity
from murre.fusion.ply import read_mesh_ply, read_points_ply, write_points_ply
from murre.fusion.views import fusion_views, read_depth_file
from murre.sfm import load_sfm

__all__ = ["ExportOptions", "MetricTransform", "ExportView", "export", "export_nerfstudio", "export_colmap",
           "export_depth", "metric_transform", "export_views", "sample_surface", "load_export_points",
           "opencv_to_opengl_c2w", "png16_global_scale", "FORMATS"]

FORMATS = ("nerfstudio", "colmap", "depth")
PNG16_MAX = 65535


class ExportError(UsageError):
    """An export cannot be written (one line naming the file)."""


@dataclass
class ExportOptions:
    frame: str = "sfm"  # sfm | metric: the frame (and units) of poses, points and depth
    points: str = "auto"  # auto (mesh > points > sfm) | mesh | points | sfm: source of the 3D points
    num_points: int = 100_000  # points sampled on the mesh (points/sfm sources: all points, subsampled to this)
    images: str = "link"  # link (symlinks) | copy | none: the images beside the export
    gt_unit_m: float = 1.0  # metres per ground-truth unit (DTU: 0.001)
    metric_scale: float | None = None  # metres per SfM unit, overriding the GT transform (R = I, t = 0)
    track_tolerance: float = 0.01  # COLMAP tracks: relative depth agreement for a point to be seen by a view
    seed: int = 0

    def validate(self) -> None:
        if self.frame not in ("sfm", "metric"):
            raise ExportError(f"frame must be sfm or metric, got {self.frame!r}")
        if self.points not in ("auto", "mesh", "points", "sfm"):
            raise ExportError(f"points must be one of auto, mesh, points, sfm, got {self.points!r}")
        if self.images not in ("link", "copy", "none"):
            raise ExportError(f"images must be link, copy or none, got {self.images!r}")
        if self.num_points < 1:
            raise ExportError(f"num_points must be >= 1, got {self.num_points}")
        if not self.gt_unit_m > 0 or (self.metric_scale is not None and not self.metric_scale > 0):
            raise ExportError("gt_unit_m and metric_scale must be > 0")


# ------------------------------------------------------------------------------------------ frames
@dataclass(frozen=True)
class MetricTransform(Similarity):
    """x_metric = scale * R @ x_sfm + t (metres): the evaluation's similarity, expressed in metres."""

    def points(self, X: np.ndarray) -> np.ndarray:
        return self.apply(X)

    def cam_from_world(self, T: np.ndarray) -> np.ndarray:
        """The 3x4 world-to-camera pose of the same camera in the metric frame (camera axes kept, scaled)."""
        Rc, tc = np.asarray(T, np.float64)[:, :3], np.asarray(T, np.float64)[:, 3]
        Rn = Rc @ self.R.T
        return np.concatenate([Rn, (self.scale * tc - Rn @ self.t)[:, None]], axis=1)

    def to_dict(self) -> dict:
        return {"scale": float(self.scale), "R": np.asarray(self.R).tolist(), "t": np.asarray(self.t).tolist(),
                "source": self.source, "convention": "x_metres = scale * R @ x_sfm + t"}


def metric_transform(work_dir: Path | str, gt_unit_m: float = 1.0, metric_scale: float | None = None
                     ) -> MetricTransform | None:
    """The SfM -> metres transform: ``metric_scale`` when given, else the GT similarity of ``metrics.json``
    (written by the evaluation stage when the scene has ground truth) times ``gt_unit_m``; else None."""
    if metric_scale is not None:
        return MetricTransform(scale=float(metric_scale), source="given (metric_scale)")
    p = Path(work_dir) / "metrics.json"
    if not p.is_file():
        return None
    try:
        al = (json.loads(p.read_text()) or {}).get("alignment")
    except (OSError, ValueError):
        raise ExportError(f"{p}: cannot read the evaluation's metrics (delete it or rerun force=[evaluation])") from None
    if not al:
        return None
    R = np.asarray(al.get("R", np.eye(3)), np.float64)
    t = np.asarray(al.get("t", np.zeros(3)), np.float64)
    s = float(al.get("scale", 1.0))
    if R.shape != (3, 3) or t.shape != (3,) or not s > 0:
        raise ExportError(f"{p}: alignment is not a similarity (scale, R 3x3, t 3)")
    return MetricTransform(scale=s * gt_unit_m, R=R, t=t * gt_unit_m,
                           source=f"ground truth ({al.get('source', '?')}) x {gt_unit_m:g} m per GT unit")


def opencv_to_opengl_c2w(cam_from_world: np.ndarray) -> np.ndarray:
    """4x4 camera-to-world with OpenGL camera axes (nerfstudio) from an OpenCV 3x4 world-to-camera pose."""
    T = np.eye(4)
    T[:3] = np.asarray(cam_from_world, np.float64)
    c2w = np.linalg.inv(T)
    c2w[:3, 1:3] *= -1.0
    return c2w


# ------------------------------------------------------------------------------------------ views
@dataclass
class ExportView:
    name: str
    width: int
    height: int
    K: np.ndarray  # 3x3, COLMAP pixel convention
    cam_from_world: np.ndarray  # 3x4 in the export frame
    image_path: Path
    depth_path: Path
    depth_scale: float = 1.0  # export-frame units per SfM unit

    def load_depth(self) -> np.ndarray:
        """float32 (height, width) z-depth in the export frame's units, 0 = none."""

        d = read_depth_file(self.depth_path)
        if d.shape != (self.height, self.width):
            import cv2

            d = cv2.resize(d, (self.width, self.height), interpolation=cv2.INTER_NEAREST)
        return (d * np.float32(self.depth_scale)).astype(np.float32)


def export_views(work_dir: Path | str, transform: MetricTransform | None = None,
                 log: Callable[[str], None] = print) -> list[ExportView]:
    """The registered views with a finished depth map, in the SfM frame or (``transform``) the metric one."""

    out = []
    for v in fusion_views(work_dir, log=log):
        T = np.asarray(v.cam_from_world, np.float64)
        if transform is not None:
            T = transform.cam_from_world(T)
        out.append(ExportView(v.name, int(v.width), int(v.height), np.asarray(v.K, np.float64), T,
                              Path(v.image_path), Path(v.depth_path),
                              transform.scale if transform is not None else 1.0))
    return out


def _stems(names: Sequence[str]) -> dict[str, str]:
    """Image name -> name without its extension (sub-folders kept); two images with one stem are an error."""
    out, seen = {}, {}
    for n in names:
        s = Path(n).with_suffix("").as_posix()
        if s in seen:
            raise ExportError(f"images {seen[s]!r} and {n!r} have the same stem: their depth files would collide")
        seen[s] = n
        out[n] = s
    return out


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


def load_export_points(work_dir: Path | str, options: ExportOptions) -> tuple[np.ndarray, np.ndarray, str]:
    """(points (N, 3) in the SfM frame, colours (N, 3) uint8, source) from the fused mesh, the fused point
    cloud or the SfM points (``options.points``; auto: the first that exists)."""

    work = Path(work_dir)
    order = {"auto": ("mesh", "points", "sfm")}.get(options.points, (options.points,))
    rng = np.random.default_rng(options.seed)
    for src in order:
        if src == "mesh" and (work / "mesh.ply").is_file():
            V, F, C = read_mesh_ply(work / "mesh.ply")
            if len(F) == 0:
                if options.points == "mesh":
                    raise ExportError(f"{work / 'mesh.ply'}: the fused mesh has no triangles")
                continue
            P, Cs, _ = sample_surface(V, F, C, options.num_points, options.seed)
            return P, _u8(Cs, len(P)), "mesh"
        if src == "points" and (work / "points.ply").is_file():
            P, C = read_points_ply(work / "points.ply")
            if len(P) == 0:
                continue
            keep = np.sort(rng.choice(len(P), options.num_points, replace=False)) if len(P) > options.num_points else slice(None)
            return np.asarray(P)[keep], _u8(None if C is None else np.asarray(C)[keep], len(np.asarray(P)[keep])), "points"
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
            return P, C, "sfm"
    wanted = "mesh.ply, points.ply or SfM points" if options.points == "auto" else f"{options.points} points"
    raise ExportError(f"{work}: no {wanted} to export (run the fusion stage first)")


def _u8(C: np.ndarray | None, n: int) -> np.ndarray:
    if C is None:
        return np.full((n, 3), 128, np.uint8)
    C = np.asarray(C)
    if C.dtype == np.uint8:
        return C
    return np.clip(np.asarray(C, np.float64) * 255.0 + 0.5, 0, 255).astype(np.uint8)


# ------------------------------------------------------------------------------------------ writing helpers
class _Staging:
    """An output folder built in a temporary sibling and renamed into place at the end."""

    def __init__(self, out_dir: Path):
        self.out = Path(out_dir)
        self.out.parent.mkdir(parents=True, exist_ok=True)
        for left in [*self.out.parent.glob(f".tmp_{self.out.name}.*"), *self.out.parent.glob(f".old_{self.out.name}.*")]:
            shutil.rmtree(left, ignore_errors=True)  # left by an export that was killed
        self.tmp = Path(tempfile.mkdtemp(prefix=f".tmp_{self.out.name}.", dir=self.out.parent))

    def commit(self) -> Path:
        old = None
        if self.out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".old_{self.out.name}.", dir=self.out.parent))
            os.replace(self.out, old / "x")
        os.replace(self.tmp, self.out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return self.out

    def abort(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)


def _place_image(src: Path, dst: Path, mode: str) -> None:
    if not src.is_file():
        raise ExportError(f"{src}: image not found (the SfM stage's image folder)")
    dst.parent.mkdir(parents=True, exist_ok=True)
    if mode == "link":
        os.symlink(src.resolve(), dst)
    else:
        shutil.copy2(src, dst)


def png16_global_scale(max_depth: float, metres: bool) -> float:
    """One scale for every view (depth = value x scale): 1 mm when metric depth fits in 16 bits, else the
    largest depth over 65535 (so nothing overflows)."""
    if metres and max_depth <= PNG16_MAX * 0.001:
        return 0.001
    return max_depth / PNG16_MAX if max_depth > 0 else 1.0


def _write_png16(path: Path, depth: np.ndarray, scale: float) -> None:
    import cv2

    q = np.zeros(depth.shape, np.uint16)
    ok = np.isfinite(depth) & (depth > 0)
    q[ok] = np.clip(np.rint(depth[ok] / scale), 0, PNG16_MAX).astype(np.uint16)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), q):
        raise ExportError(f"{path}: cannot write PNG")


def _write_depth_folder(views: Sequence[ExportView], folder: Path, units: str, metres: bool,
                        stems: dict[str, str]) -> dict:
    """``folder/<stem>.npy`` (float32) and ``folder/<stem>.png`` (uint16, one scale for all views,
    ``folder/depth_scale.json``); returns the scale record."""
    dmax = 0.0
    for v in views:  # first pass: the global maximum (one view in memory at a time)
        d = v.load_depth()
        if (d > 0).any():
            dmax = max(dmax, float(d.max()))
    scale = png16_global_scale(dmax, metres)
    for v in views:
        d = v.load_depth()
        p = folder / f"{stems[v.name]}.npy"
        p.parent.mkdir(parents=True, exist_ok=True)
        np.save(p, d)
        _write_png16(folder / f"{stems[v.name]}.png", d, scale)
    rec = {"scale": scale, "units": units, "max_depth": dmax, "views": len(views),
           "note": "z-depth along the optical axis; depth = png value * scale; .npy holds the depth itself; 0 = no depth"}
    (folder / "depth_scale.json").write_text(json.dumps(rec, indent=1))
    return rec


def _resolve_frame(work: Path, options: ExportOptions) -> tuple[MetricTransform | None, MetricTransform | None]:
    """(transform to apply to the export, the metric transform if any)."""
    mt = metric_transform(work, options.gt_unit_m, options.metric_scale)
    if options.frame == "metric":
        if mt is None:
            raise ExportError(f"{work / 'metrics.json'}: frame=metric needs the scene's ground-truth alignment "
                              "(metrics.json from the evaluation stage) or metric_scale=<metres per SfM unit>")
        return mt, mt
    return None, mt


def _provenance(work: Path, options: ExportOptions, transform: MetricTransform | None, **extra) -> dict:
    return {"murre_version": murre.__version__, "work_dir": str(work.resolve()), "frame": options.frame,
            "units": "metres" if transform is not None else "sfm",
            "transform_from_sfm": transform.to_dict() if transform is not None else None, **extra}


def _scene_for_export(work_dir: Path | str, options: ExportOptions | None, log: Callable[[str], None]):
    """What the nerfstudio and COLMAP exports both start from: validated options, the frame's transform,
    the views and their file stems, and the points (colours, source) in that frame."""
    o = options or ExportOptions()
    o.validate()
    work = Path(work_dir)
    transform, _ = _resolve_frame(work, o)
    views = export_views(work, transform, log=log)
    stems = _stems([v.name for v in views])
    P, C, src = load_export_points(work, o)
    if transform is not None:
        P = transform.points(P)
    return o, work, transform, views, stems, (P, C, src)


# ------------------------------------------------------------------------------------------ nerfstudio
def export_nerfstudio(work_dir: Path | str, out_dir: Path | str, options: ExportOptions | None = None,
                      log: Callable[[str], None] = print) -> Path:
    """``OUT/transforms.json`` + ``OUT/images/`` + ``OUT/depth/<stem>.npy`` + ``OUT/points3D.ply``."""

    o, work, transform, views, stems, (P, C, src) = _scene_for_export(work_dir, options, log)
    stage = _Staging(Path(out_dir))
    try:
        intr = [(float(v.K[0, 0]), float(v.K[1, 1]), float(v.K[0, 2]), float(v.K[1, 2]), v.width, v.height)
                for v in views]
        shared = len(set(intr)) == 1
        keys = ("fl_x", "fl_y", "cx", "cy", "w", "h")
        frames = []
        for v, k in zip(views, intr):
            img_rel = f"images/{v.name}"
            if o.images != "none":
                _place_image(v.image_path, stage.tmp / img_rel, o.images)
            else:
                img_rel = os.path.relpath(v.image_path.resolve(), Path(out_dir).resolve())
            depth_rel = f"depth/{stems[v.name]}.npy"
            (stage.tmp / depth_rel).parent.mkdir(parents=True, exist_ok=True)
            np.save(stage.tmp / depth_rel, v.load_depth())
            fr = {"file_path": img_rel, "transform_matrix": opencv_to_opengl_c2w(v.cam_from_world).tolist(),
                  "depth_file_path": depth_rel}
            if not shared:
                fr.update({kk: (int(val) if kk in ("w", "h") else val) for kk, val in zip(keys, k)})
            frames.append(fr)
        write_points_ply(stage.tmp / "points3D.ply", P, colors=C)
        meta: dict = {"camera_model": "OPENCV"}
        if shared:
            meta.update({kk: (int(val) if kk in ("w", "h") else val) for kk, val in zip(keys, intr[0])})
        meta.update({"frames": frames, "ply_file_path": "points3D.ply", "depth_unit_scale_factor": 1.0,
                     "applied_transform": np.eye(4)[:3].tolist(),
                     "murre": _provenance(work, o, transform, points_source=src, num_points=int(len(P)),
                                          depth="float32 .npy z-depth in world units (x depth_unit_scale_factor)")})
        (stage.tmp / "transforms.json").write_text(json.dumps(meta, indent=1))
    except BaseException:
        stage.abort()
        raise
    out = stage.commit()
    log(f"[export] nerfstudio: {len(views)} frames, {len(P)} points ({src}) -> {out / 'transforms.json'}")
    return out


# ------------------------------------------------------------------------------------------ COLMAP
def _tracks(P: np.ndarray, views: Sequence[ExportView], tol: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per view: (indices of the points its depth map agrees with, their pixel coordinates (COLMAP))."""
    out = []
    for v in views:
        d = v.load_depth()
        Xc = P @ v.cam_from_world[:, :3].T + v.cam_from_world[:, 3]
        z = Xc[:, 2]
        front = z > 1e-12
        uv = np.full((len(P), 2), -1.0)
        uv[front] = (Xc[front] @ v.K.T)[:, :2] / z[front, None]
        inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < v.width) & (uv[:, 1] >= 0) & (uv[:, 1] < v.height)
        idx = np.nonzero(inside)[0]
        col, row = np.floor(uv[idx, 0]).astype(int), np.floor(uv[idx, 1]).astype(int)
        dz = d[row, col]
        ok = (dz > 0) & (np.abs(dz - z[idx]) <= tol * z[idx])
        out.append((idx[ok], uv[idx[ok]]))
    return out


def export_colmap(work_dir: Path | str, out_dir: Path | str, options: ExportOptions | None = None,
                  log: Callable[[str], None] = print) -> Path:
    """``OUT/sparse/0`` (pycolmap) + ``OUT/images/`` + ``OUT/depths/<stem>.npy|.png`` (+ depth_scale.json)."""
    import pycolmap

    o, work, transform, views, stems, (P, C, src) = _scene_for_export(work_dir, options, log)
    stage = _Staging(Path(out_dir))
    try:
        rec = pycolmap.Reconstruction()
        tracks = _tracks(P, views, o.track_tolerance)
        cam_ids: dict[tuple, int] = {}
        elements: list[list] = [[] for _ in range(len(P))]
        for image_id, (v, (idx, uv)) in enumerate(zip(views, tracks), start=1):
            params = (float(v.K[0, 0]), float(v.K[1, 1]), float(v.K[0, 2]), float(v.K[1, 2]))
            key = (v.width, v.height, params)
            if key not in cam_ids:
                cam = pycolmap.Camera(model="PINHOLE", width=v.width, height=v.height, params=list(params),
                                      camera_id=len(cam_ids) + 1)
                rec.add_camera_with_trivial_rig(cam)
                cam_ids[key] = cam.camera_id
            img = pycolmap.Image(name=v.name, keypoints=np.ascontiguousarray(uv, np.float64),
                                 camera_id=cam_ids[key], image_id=image_id)
            pose = pycolmap.Rigid3d(pycolmap.Rotation3d(v.cam_from_world[:, :3]), v.cam_from_world[:, 3].copy())
            rec.add_image_with_trivial_frame(img, pose)
            for k, i in enumerate(idx):
                elements[i].append((image_id, k))
            if o.images != "none":
                _place_image(v.image_path, stage.tmp / "images" / v.name, o.images)
        for i in range(len(P)):
            track = pycolmap.Track([pycolmap.TrackElement(a, b) for a, b in elements[i]])
            rec.add_point3D(P[i], track, C[i])
        model = stage.tmp / "sparse" / "0"
        model.mkdir(parents=True)
        rec.write_binary(str(model))
        scale = _write_depth_folder(views, stage.tmp / "depths", "metres" if transform is not None else "sfm",
                                    transform is not None, stems)
        seen = sum(1 for e in elements if e)
        (stage.tmp / "murre_export.json").write_text(json.dumps(_provenance(
            work, o, transform, points_source=src, num_points=int(len(P)), points_seen=seen, depth_scale=scale,
            images="images/ (symlinks)" if o.images == "link" else ("images/" if o.images == "copy" else None)),
            indent=1))
    except BaseException:
        stage.abort()
        raise
    out = stage.commit()
    log(f"[export] colmap: {len(views)} images, {len(P)} points ({src}; {seen} seen by a view) -> {out / 'sparse' / '0'}")
    return out


# ------------------------------------------------------------------------------------------ depth
def export_depth(work_dir: Path | str, out_dir: Path | str, options: ExportOptions | None = None,
                 log: Callable[[str], None] = print) -> Path:
    """``OUT/sfm/<stem>.npy|.png`` (+ depth_scale.json) and, with a metric transform, ``OUT/metres/`` too."""
    o = options or ExportOptions()
    o.validate()
    work = Path(work_dir)
    _, mt = _resolve_frame(work, o)
    stage = _Staging(Path(out_dir))
    try:
        views = export_views(work, None, log=log)
        stems = _stems([v.name for v in views])
        recs = {"sfm": _write_depth_folder(views, stage.tmp / "sfm", "sfm", False, stems)}
        if mt is not None:
            recs["metres"] = _write_depth_folder(export_views(work, mt, log=lambda s: None), stage.tmp / "metres",
                                                 "metres", True, stems)
        (stage.tmp / "murre_export.json").write_text(json.dumps(_provenance(
            work, o, None, metric_transform=mt.to_dict() if mt is not None else None, folders=recs,
            names={stems[v.name]: v.name for v in views}), indent=1))
    except BaseException:
        stage.abort()
        raise
    out = stage.commit()
    log(f"[export] depth: {len(views)} views -> {out / 'sfm'}" + (f" and {out / 'metres'}" if mt is not None else
                                                                   " (no metric transform: SfM units only)"))
    return out


def export(work_dir: Path | str, fmt: str, out_dir: Path | str | None = None, options: ExportOptions | None = None,
           log: Callable[[str], None] = print) -> Path:
    """Export ``work_dir`` as ``fmt`` (nerfstudio | colmap | depth) into ``out_dir`` (default WORK/export/<fmt>)."""
    work = Path(work_dir)
    if not work.is_dir():
        raise ExportError(f"{work}: work folder does not exist")
    if fmt not in FORMATS:
        raise ExportError(f"unknown export format {fmt!r} (formats: {', '.join(FORMATS)})")
    out = Path(out_dir) if out_dir is not None else work / "export" / fmt
    fn = {"nerfstudio": export_nerfstudio, "colmap": export_colmap, "depth": export_depth}[fmt]
    return fn(work, out, options, log=log)
