"""Waymo protocol (Murre's image-space variant): LiDAR projected to z-depth at the prediction's resolution,
per-frame RMSE with the prediction clipped to 80 m, mean over frames, then over sequences.

``../shared/docs/eval_protocols.md`` section 6.  Data: the NOTR/EmerNeRF processed layout::

    DATA/{idx:03d}/images/{t:03d}_{cam}.jpg   cam 0 FRONT, 1 FRONT_LEFT, 2 FRONT_RIGHT, 3 SIDE_LEFT, 4 SIDE_RIGHT
    DATA/{idx:03d}/ego_pose/{t:03d}.txt       ego -> world 4x4
    DATA/{idx:03d}/extrinsics/{cam}.txt       cam -> ego 4x4, Waymo camera axes (x forward, y left, z up)
    DATA/{idx:03d}/intrinsics/{cam}.txt       fu fv cu cv k1 k2 p1 p2 k3 (one number per line or one line)
    DATA/{idx:03d}/lidar/{t:03d}.bin          float32 N x 14: origin xyz, point xyz (ego frame), flow xyz,
                                              flow class, ground, intensity, elongation, laser id (0 TOP ..)

Per frame (one (timestep, camera) image): the LiDAR points (of the selected lasers) are moved into the
OpenCV camera frame (cam_to_ego_opencv = cam_to_ego_waymo @ OPENCV_TO_WAYMO), projected with the
intrinsics scaled to the prediction's size (no depth map is resized), kept if z > 0 and inside the
image, pixel = floor(u), floor(v) (as Murre's ``get_sparse_depth`` does with ``int()``), nearest z per
pixel.  RMSE over the pixels with LiDAR: sqrt(mean((clip(pred, 0, 80) - lidar)^2)).  Distortion and
rolling shutter are ignored (as EmerNeRF does).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from murre.benchmarks.base import SceneSpec
from murre.benchmarks.paper import waymo_static32
from murre.evaluation.common import EvaluationError, read_matrix
from murre.evaluation.metrics import depth_metrics
from murre.scene import KnownView, invert_pose, opencv_to_colmap_K

__all__ = ["OPENCV_TO_WAYMO", "CAMERA_NAMES", "WaymoFrame", "read_intrinsics_notr", "load_lidar", "project_lidar",
           "rmse_frame", "frame_errors", "evaluate_waymo_scene", "notr_frames", "find_prediction"]

#: Maps OpenCV camera axes (x right, y down, z forward) to Waymo's (x forward, y left, z up).
OPENCV_TO_WAYMO = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], np.float64)
CAMERA_NAMES = {0: "FRONT", 1: "FRONT_LEFT", 2: "FRONT_RIGHT", 3: "SIDE_LEFT", 4: "SIDE_RIGHT"}


@dataclass
class WaymoFrame:
    timestep: int
    camera: int
    image: Path

    @property
    def name(self) -> str:
        return self.image.name


def read_intrinsics_notr(path: Path | str) -> tuple[np.ndarray, np.ndarray]:
    """(K 3x3 with integer pixel centres, distortion k1 k2 p1 p2 k3) from a NOTR intrinsics file."""
    path = Path(path)
    if not path.is_file():
        raise EvaluationError(f"{path}: intrinsics file does not exist")
    try:
        vals = [float(t) for t in path.read_text().replace(",", " ").split()]
    except ValueError as e:
        raise EvaluationError(f"{path}: {str(e).split(': ', 1)[-1]} is not a number (fu fv cu cv [k1 k2 p1 p2 k3] "
                              f"expected)") from None
    if not np.isfinite(vals).all():
        raise EvaluationError(f"{path}: intrinsics are not finite (NaN or inf)")
    if len(vals) < 4:
        raise EvaluationError(f"{path}: expected fu fv cu cv [k1 k2 p1 p2 k3], got {len(vals)} numbers")
    fu, fv, cu, cv = vals[:4]
    return np.array([[fu, 0, cu], [0, fv, cv], [0, 0, 1.0]]), np.array(vals[4:9])


def load_lidar(path: Path | str, lasers: Sequence[int] | None = None) -> np.ndarray:
    """LiDAR points (ego frame) of one timestep, optionally of the given laser ids only."""
    path = Path(path)
    if not path.is_file():
        raise EvaluationError(f"{path}: LiDAR file does not exist")
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % 14:
        raise EvaluationError(f"{path}: size is not a multiple of 14 float32 (N x 14 expected)")
    raw = raw.reshape(-1, 14)
    if lasers is not None:
        raw = raw[np.isin(raw[:, 13].astype(np.int64), np.asarray(list(lasers), np.int64))]
    return raw[:, 3:6].astype(np.float64)


def scale_intrinsics(K: np.ndarray, src_size: tuple[int, int], dst_size: tuple[int, int]) -> np.ndarray:
    """Integer-centre K of a ``src_size`` (W, H) image resized to ``dst_size`` (exact for area-style
    resizes: the half-pixel shift is applied before and after scaling)."""
    sx, sy = dst_size[0] / src_size[0], dst_size[1] / src_size[1]
    K = np.array(K, np.float64, copy=True)
    K[0, 0] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K


def project_lidar(points_ego: np.ndarray, cam_to_ego_opencv: np.ndarray, K: np.ndarray, width: int, height: int,
                  pixel: str = "floor", ego_to_world: np.ndarray | None = None,
                  cam_to_world: np.ndarray | None = None) -> np.ndarray:
    """Sparse (H, W) z-depth map (0 = no LiDAR), nearest point per pixel.

    Points go ego -> world (``ego_to_world``) -> camera (inverse of ``cam_to_world``, default
    ``ego_to_world @ cam_to_ego_opencv``); with neither given the camera is placed in the ego frame.
    ``pixel``: ``floor`` (Murre) or ``round`` (nearest pixel centre) of the integer-centre coordinates.
    """
    X = np.asarray(points_ego, np.float64).reshape(-1, 3)
    E = np.eye(4) if ego_to_world is None else np.asarray(ego_to_world, np.float64)
    C = E @ np.asarray(cam_to_ego_opencv, np.float64) if cam_to_world is None else np.asarray(cam_to_world, np.float64)
    T = np.linalg.inv(C) @ E  # ego -> camera
    Xc = X @ T[:3, :3].T + T[:3, 3]
    z = Xc[:, 2]
    ok = z > 0
    Xc, z = Xc[ok], z[ok]
    u = K[0, 0] * Xc[:, 0] / z + K[0, 1] * Xc[:, 1] / z + K[0, 2]
    v = K[1, 1] * Xc[:, 1] / z + K[1, 2]
    if pixel == "floor":
        ui, vi = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    elif pixel == "round":
        ui, vi = np.floor(u + 0.5).astype(np.int64), np.floor(v + 0.5).astype(np.int64)
    else:
        raise ValueError(f"pixel must be 'floor' or 'round', got {pixel!r}")
    inside = (ui >= 0) & (ui < width) & (vi >= 0) & (vi < height)
    ui, vi, z = ui[inside], vi[inside], z[inside]
    depth = np.full(height * width, np.inf)
    np.minimum.at(depth, vi * width + ui, z)
    depth[~np.isfinite(depth)] = 0.0
    return depth.reshape(height, width)


def frame_errors(pred: np.ndarray, lidar_depth: np.ndarray, clip: float | None = 80.0,
                 gt_max_depth: float | None = None) -> np.ndarray:
    """Signed errors clip(pred, 0, clip) - lidar at the LiDAR pixels (optionally GT <= gt_max_depth)."""
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(lidar_depth, np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction {pred.shape} and LiDAR depth {gt.shape} differ in shape")
    d = np.clip(pred, 0, clip) if clip is not None else pred
    m = gt > 0
    if gt_max_depth is not None:
        m &= gt <= gt_max_depth
    return d[m] - gt[m]


def rmse_frame(pred: np.ndarray, lidar_depth: np.ndarray, clip: float | None = 80.0,
               gt_max_depth: float | None = None) -> float:
    e = frame_errors(pred, lidar_depth, clip, gt_max_depth)
    return float(np.sqrt(np.mean(e ** 2))) if e.size else float("nan")


def notr_frames(scene_dir: Path | str, cameras: Sequence[int] = (0, 1, 2), start: int | None = None,
                end: int | None = None) -> list[WaymoFrame]:
    """(timestep, camera) images of a NOTR scene, sorted by timestep then camera; ``[start, end)``."""
    img_dir = Path(scene_dir) / "images"
    if not img_dir.is_dir():
        raise EvaluationError(f"{img_dir}: folder does not exist")
    out = []
    for p in img_dir.iterdir():
        parts = p.stem.split("_")
        if len(parts) != 2 or not all(s.isdigit() for s in parts):
            continue
        t, c = int(parts[0]), int(parts[1])
        if c in cameras and (start is None or t >= start) and (end is None or t < end):
            out.append(WaymoFrame(t, c, p))
    if not out:
        raise EvaluationError(f"{img_dir}: no images <t>_<cam>.jpg for cameras {list(cameras)}")
    return sorted(out, key=lambda f: (f.timestep, f.camera))


def find_prediction(pred_dir: Path | str, name: str) -> Path | None:
    """``pred_dir/depth/<name>.npy`` (murre's naming), else ``<stem>.npy`` there or in ``pred_dir``."""
    pred_dir = Path(pred_dir)
    stem = Path(name).stem
    for cand in (pred_dir / "depth" / f"{name}.npy", pred_dir / "depth" / f"{stem}.npy",
                 pred_dir / f"{name}.npy", pred_dir / f"{stem}.npy"):
        if cand.is_file():
            return cand
    return None


def _read_prediction(path: Path) -> np.ndarray:
    """A predicted depth map (``.npy``, (H, W) or (1, H, W) / (H, W, 1)) as float64; an unreadable file or
    another shape is an error naming the file."""
    try:
        pred = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise EvaluationError(f"{path}: cannot read depth prediction ({msg}): truncated or corrupt") from None
    if pred.ndim == 3 and 1 in (pred.shape[0], pred.shape[-1]):
        pred = pred.squeeze(0 if pred.shape[0] == 1 else -1)
    if pred.ndim != 2 or not np.issubdtype(pred.dtype, np.number):
        raise EvaluationError(f"{path}: depth prediction must be a 2-D numeric array, got shape {pred.shape} "
                              f"dtype {pred.dtype}")
    return pred.astype(np.float64)


def _image_size(path: Path) -> tuple[int, int]:
    from PIL import Image

    with Image.open(path) as im:
        return im.size


def evaluate_waymo_scene(scene_dir: Path | str, pred_dir: Path | str, cameras: Sequence[int] = (0, 1, 2),
                         lasers: Sequence[int] | None = (0, 1, 2, 3, 4), clip: float | None = 80.0,
                         gt_max_depth: float | None = None, pixel: str = "floor", start: int | None = None,
                         end: int | None = None, missing: str = "error", collect_errors: bool = False,
                         error_sample: int = 20000, seed: int = 0) -> dict:
    """Scene RMSE = mean over frames of the per-frame RMSE.  ``missing``: ``error`` or ``skip`` frames
    without a prediction.  ``collect_errors`` returns a seeded sample of signed errors (histograms)."""
    scene_dir = Path(scene_dir)
    frames = notr_frames(scene_dir, cameras, start, end)
    intr, extr, sizes = {}, {}, {}
    rmses, names, n_px, missing_names = [], [], [], []
    errs = []
    rng = np.random.default_rng(seed)
    lidar_cache: dict[int, np.ndarray] = {}
    extra: dict[str, list] = {k: [] for k in ("abs_rel", "sq_rel", "rmse_log", "delta1", "delta2", "delta3")}
    for f in frames:
        pred_path = find_prediction(pred_dir, f.name)
        if pred_path is None:
            if missing == "skip":
                missing_names.append(f.name)
                continue
            raise EvaluationError(f"{pred_dir}: no depth prediction for {f.name} (depth/{f.name}.npy)")
        if f.camera not in intr:
            intr[f.camera] = read_intrinsics_notr(scene_dir / "intrinsics" / f"{f.camera}.txt")[0]
            extr[f.camera] = read_matrix(scene_dir / "extrinsics" / f"{f.camera}.txt", (4, 4), "extrinsics") @ OPENCV_TO_WAYMO
            sizes[f.camera] = _image_size(f.image)
        pred = _read_prediction(pred_path)
        h, w = pred.shape
        K = scale_intrinsics(intr[f.camera], sizes[f.camera], (w, h))
        if f.timestep not in lidar_cache:
            lidar_cache = {f.timestep: load_lidar(scene_dir / "lidar" / f"{f.timestep:03d}.bin", lasers)}
        ego_file = scene_dir / "ego_pose" / f"{f.timestep:03d}.txt"
        E = read_matrix(ego_file, (4, 4), "ego pose") if ego_file.is_file() else np.eye(4)
        gt = project_lidar(lidar_cache[f.timestep], extr[f.camera], K, w, h, pixel=pixel, ego_to_world=E)
        e = frame_errors(pred, gt, clip, gt_max_depth)
        if e.size == 0:
            continue
        dm = depth_metrics(np.clip(pred, 0, clip) if clip is not None else pred, gt, mask=gt > 0,
                           min_depth=0.0, max_depth=gt_max_depth)
        for k in extra:
            extra[k].append(dm[k])
        rmses.append(float(np.sqrt(np.mean(e ** 2))))
        n_px.append(int(e.size))
        names.append(f.name)
        if collect_errors:
            k = min(error_sample, e.size)
            errs.append(e[rng.choice(e.size, k, replace=False)] if k < e.size else e)
    if not rmses:
        raise EvaluationError(f"{scene_dir}: no frame with both a prediction and LiDAR depth")
    out = {"rmse": float(np.mean(rmses)), "num_frames": len(rmses), "num_missing": len(missing_names),
           "mean_lidar_pixels": float(np.mean(n_px)), "frame_rmse": dict(zip(names, rmses)),
           **{k: float(np.nanmean(v)) for k, v in extra.items()}}  # frame means of the other depth metrics
    if collect_errors:
        out["errors"] = np.concatenate(errs)
    return out


# ----------------------------------------------------------------------------------------------------
# the driver's hooks: scenes, scoring, known views (murre.benchmarks.harness)


def specs(cfg: dict, keys: list) -> list[SceneSpec]:
    """The Waymo scenes named by ``keys`` (the config's scene list)."""
    table = {r["index"]: r for r in waymo_static32()}
    root = Path(cfg["data_root"])
    out = []
    for k in keys:
        k = f"{int(k):03d}" if str(k).isdigit() else str(k)
        r = table.get(k)
        label = r["short"] if r else k
        out.append(SceneSpec(k, label, root / k, dict(r or {})))
    return out


def frame_range(cfg, spec) -> tuple[int | None, int | None]:
    p = cfg["benchmark"]["protocol"]
    if p["frame_range"] == "all":
        return None, None
    if p["frame_range"] != "streetsurf":
        raise EvaluationError(f"benchmark.protocol.frame_range must be 'all' or 'streetsurf', got {p['frame_range']!r}")
    s, n = spec.extra.get("start"), spec.extra.get("n_frames")
    return s, (None if n is None else (s or 0) + n)


def score(cfg: dict, spec: SceneSpec, pred: Path, ctx: dict) -> dict:
    """Score one Waymo scene's prediction with the protocol in ``cfg.benchmark.protocol``."""
    p = cfg["benchmark"]["protocol"]
    start, end = frame_range(cfg, spec)
    m = evaluate_waymo_scene(spec.data_dir, pred, cameras=p["cameras"], lasers=p["lasers"], clip=p["clip"],
                             gt_max_depth=p["gt_max_depth"], pixel=p["pixel"], start=start, end=end,
                             missing=p["missing_frames"], collect_errors=bool(cfg["plots"]),
                             seed=cfg["seed"])
    if "errors" in m:
        ctx.setdefault("errors", {})[spec.label] = m.pop("errors")
    return m


def views(cfg: dict, spec: SceneSpec):
    """(known views, image folder) of one Waymo scene, for ``run=true`` (``benchmark.prepare``)."""
    p = cfg["benchmark"]["protocol"]
    pp = cfg["benchmark"]["prepare"]
    start, end = frame_range(cfg, spec)
    frames = notr_frames(spec.data_dir, p["cameras"], start, end)[:: int(pp["view_stride"])]
    base = None
    views = []
    cams = {}
    for f in frames:
        if f.camera not in cams:
            K, dist = read_intrinsics_notr(spec.data_dir / "intrinsics" / f"{f.camera}.txt")
            c2e = read_matrix(spec.data_dir / "extrinsics" / f"{f.camera}.txt", (4, 4), "extrinsics") @ OPENCV_TO_WAYMO
            cams[f.camera] = (K, dist, c2e, _image_size(f.image))
        K, dist, c2e, (w, h) = cams[f.camera]
        E = read_matrix(spec.data_dir / "ego_pose" / f"{f.timestep:03d}.txt", (4, 4), "ego pose")
        if base is None:  # re-base the world at the first ego pose (metres; keeps coordinates small)
            base = np.linalg.inv(E)
        c2w = base @ E @ c2e
        Kc = opencv_to_colmap_K(K)
        if pp["camera_model"] == "OPENCV":
            params = np.array([Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2], dist[0], dist[1], dist[2], dist[3]])
            views.append(KnownView(f.name, w, h, Kc, invert_pose(c2w), camera_model="OPENCV", camera_params=params))
        else:
            views.append(KnownView(f.name, w, h, Kc, invert_pose(c2w)))
    return views, spec.data_dir / "images"
