"""COLMAP (gsplat, the original 3DGS, OpenMVS): ``OUT/sparse/0`` (pycolmap) + ``OUT/images/`` +
``OUT/zdepth/`` (z-depth maps) + 3DGS-ready inverse depth ``OUT/depths/`` with ``OUT/sparse/0/depth_params.json``.

3DGS's depth regularisation (``python train.py -s OUT -d depths``, graphdeco-inria/gaussian-splatting) reads,
per image, ``<-d folder>/<image name without extension>.png`` as inverse depth ``value / 2**16``
(``utils/camera_utils.py``, ``loadCam``), looks its ``scale`` and ``offset`` up in ``sparse/0/depth_params.json``
under the same key (``scene/dataset_readers.py``, ``readColmapSceneInfo`` / ``readColmapCameras``; the run
exits when the file is missing), uses ``inverse depth * scale + offset`` and ignores the maps whose scale is
outside [0.2, 5] x the median scale (``scene/cameras.py``, ``Camera.__init__``).  Its own
``utils/make_depth_scale.py`` (``get_scales``, lines 8-64 of the version read) fits the scale and offset per
image against the model's points seen by it: the median and the mean absolute deviation of the SfM inverse
depths against those of the map sampled bilinearly (``cv2.remap``; here :func:`_bilinear`, which has
no 32767-point limit) at the points' 2D positions, for images
with more than 10 such points spanning more than 1e-3 in inverse depth (else scale 0, offset 0).
:func:`fit_depth_params` does the same fit on the exported model.  The PNGs share one step (the nearest depth
of all views maps to 65535), so every view's fitted scale is about the same and all pass the median test;
pixels without depth are 0 (inverse depth 0: infinitely far).  The fused mesh's sample points go into
``sparse/0/points3D.ply`` with normals, the file 3DGS would otherwise write into the export on its first run.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from murre.export.inputs import ExportView
from murre.export.options import ExportOptions
from murre.export.writing import PNG16_MAX, Staging, place_image, provenance, write_depth_folder, write_png16
from murre.fusion.ply import write_points_ply

__all__ = ["write_colmap", "view_tracks", "fit_depth_params", "GS_PNG_DIVISOR"]

GS_PNG_DIVISOR = 2.0 ** 16  # 3DGS: inverse depth = png value / 2**16


def view_tracks(P: np.ndarray, views: Sequence[ExportView], tol: float) -> list[tuple[np.ndarray, np.ndarray]]:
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


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``img`` at (x, y) as ``cv2.remap`` samples (integer coordinates are pixel centres, bilinear, the border
    replicated), for any number of points (remap's maps are limited to 32767 entries a side)."""
    h, w = img.shape
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    xa, xb = np.clip(x0, 0, w - 1), np.clip(x0 + 1, 0, w - 1)
    ya, yb = np.clip(y0, 0, h - 1), np.clip(y0 + 1, 0, h - 1)
    top = img[ya, xa] * (1 - fx) + img[ya, xb] * fx
    bottom = img[yb, xa] * (1 - fx) + img[yb, xb] * fx
    return top * (1 - fy) + bottom * fy


def fit_depth_params(inv_mono: np.ndarray, xy: np.ndarray, z: np.ndarray) -> tuple[float, float]:
    """(scale, offset) with ``inv_mono * scale + offset`` ~ 1 / z, fitted the way 3DGS's make_depth_scale.py
    does: ``inv_mono`` is the PNG / 2**16, ``xy`` the points' 2D positions (sampled as its ``cv2.remap`` does,
    bilinear, border replicated), ``z`` their depth in the camera."""
    h, w = inv_mono.shape
    z = np.asarray(z, np.float64)
    inv = np.full(z.shape, np.nan)
    np.divide(1.0, z, out=inv, where=np.isfinite(z) & (z > 0))
    m = np.asarray(xy, np.float32).reshape(-1, 2)
    ok = (m[:, 0] >= 0) & (m[:, 1] >= 0) & (m[:, 0] < w) & (m[:, 1] < h) & np.isfinite(inv)
    if ok.sum() <= 10 or np.ptp(inv[ok]) <= 1e-3:
        return 0.0, 0.0
    m, inv = m[ok], inv[ok]
    mono = _bilinear(np.asarray(inv_mono, np.float64), m[:, 0].astype(np.float64), m[:, 1].astype(np.float64))
    t_c = np.median(inv)
    s_c = np.mean(np.abs(inv - t_c))
    t_m = np.median(mono)
    s_m = np.mean(np.abs(mono - t_m))
    if not (np.isfinite(s_m) and s_m > 0):
        return 0.0, 0.0
    scale = s_c / s_m
    return float(scale), float(t_c - t_m * scale)


def _gs_depths(views: Sequence[ExportView], folder: Path, stems: dict[str, str], P: np.ndarray,
               tracks: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[dict, dict]:
    """``folder/<stem>.png`` (uint16 inverse depth, one step for all views) and the per-image depth params."""
    inv_max = 0.0
    for v in views:
        d = v.load_depth()
        if (d > 0).any():
            inv_max = max(inv_max, float(1.0 / d[d > 0].min()))
    step = inv_max / PNG16_MAX if inv_max > 0 else 1.0  # inverse depth = png value x step
    params, unreliable = {}, []
    for v, (idx, uv) in zip(views, tracks):
        d = v.load_depth()
        inv = np.where(d > 0, 1.0 / np.maximum(d, 1e-30), 0.0)
        write_png16(folder / f"{stems[v.name]}.png", inv, step)
        q = np.zeros(d.shape, np.float32)
        ok = d > 0
        q[ok] = np.clip(np.rint(inv[ok] / step), 0, PNG16_MAX)
        z = (P[idx] @ v.cam_from_world[:, :3].T + v.cam_from_world[:, 3])[:, 2]
        s, off = fit_depth_params(q / np.float32(GS_PNG_DIVISOR), uv, z)
        params[stems[v.name]] = {"scale": s, "offset": off}
        if not s > 0:
            unreliable.append(v.name)
    rec = {"folder": folder.name, "png": "inverse depth = value / 2**16 * scale + offset (sparse/0/depth_params.json)",
           "exact_scale": step * GS_PNG_DIVISOR, "exact_offset": 0.0, "views_without_fit": unreliable}
    return params, rec


def write_colmap(work: Path, out: Path, o: ExportOptions, scene, log: Callable[[str], None] = print) -> Path:
    """Write the export (checked options and folder); ``scene``: what :func:`murre.export.run.prepare` read (transform, views, stems, points)."""
    import pycolmap

    transform, views, stems, (P, C, src, N) = scene
    stage = Staging(out, "colmap")
    with stage.building() as tmp:
        rec = pycolmap.Reconstruction()
        tracks = view_tracks(P, views, o.track_tolerance)
        cam_ids: dict[tuple, int] = {}
        elements: list[list] = [[] for _ in range(len(P))]
        placed = set()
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
                placed.add(place_image(v.image_path, tmp / "images" / v.name, o.images, out / "images" / v.name))
        for i in range(len(P)):
            track = pycolmap.Track([pycolmap.TrackElement(a, b) for a, b in elements[i]])
            rec.add_point3D(P[i], track, C[i])
        model = tmp / "sparse" / "0"
        model.mkdir(parents=True)
        rec.write_binary(str(model))
        write_points_ply(model / "points3D.ply", P, colors=C, normals=N if N is not None else np.zeros_like(P))
        units = "metres" if transform is not None else "sfm"
        zrec = write_depth_folder(views, tmp / "zdepth", units, transform is not None, stems)
        gs = None
        if o.gs_depth:
            params, gs = _gs_depths(views, tmp / "depths", stems, P, tracks)
            (model / "depth_params.json").write_text(json.dumps(params, indent=2))
            if gs["views_without_fit"]:
                log(f"[export] colmap: {len(gs['views_without_fit'])} view(s) have too few points for 3DGS's depth "
                    f"scale fit (scale 0: 3DGS ignores their depth), e.g. {gs['views_without_fit'][0]!r}")
        seen = sum(1 for e in elements if e)
        prov = provenance(work, o, transform, points_source=src, num_points=int(len(P)), points_seen=seen,
                          zdepth=zrec, gs_depth=gs, images=o.images, images_placed=sorted(placed))
        stage.commit(prov)
    log(f"[export] colmap: {len(views)} images, {len(P)} points ({src}; {seen} seen by a view), images {o.images}"
        + (", 3DGS depth in depths/" if o.gs_depth else "") + f" -> {out / 'sparse' / '0'}")
    return out
