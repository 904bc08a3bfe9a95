"""Hypersim (Roberts et al., ICCV 2021) in its published layout, read directly from the HDF5 files.

Layout (``ROOT`` = the folder holding the ``ai_VVV_NNN`` scene folders)::

    ROOT/ai_001_001/images/scene_cam_00_final_hdf5/frame.0000.color.hdf5            'dataset' (768, 1024, 3) float16, linear HDR
    ROOT/ai_001_001/images/scene_cam_00_geometry_hdf5/frame.0000.depth_meters.hdf5  'dataset' (768, 1024) distance to the camera centre (m)
    ROOT/ai_001_001/images/scene_cam_00_geometry_hdf5/frame.0000.render_entity_id.hdf5  'dataset' int, -1 = no surface (optional)
    ROOT/ai_001_001/_detail/metadata_scene.csv             parameter_name,parameter_value (meters_per_asset_unit)
    ROOT/ai_001_001/_detail/cam_00/camera_keyframe_positions.hdf5      'dataset' (N, 3) camera centres, asset units
    ROOT/ai_001_001/_detail/cam_00/camera_keyframe_orientations.hdf5   'dataset' (N, 3, 3) world-from-camera rotations
    ROOT/metadata_images_split_scene_v1.csv   (optional) official split: scene_name, camera_name, frame_id,
                                               included_in_public_release, exclude_reason, split_partition_name
    ROOT/metadata_camera_parameters.csv       (optional) per-scene M_cam_from_uv (contrib/mikeroberts3000)

Conventions implemented here:

* **Cameras.** Hypersim cameras follow OpenGL: +x right, +y up, looking down -z; the orientation
  matrix's columns are the camera axes in world coordinates.  ``frame.NNNN`` is keyframe ``NNNN``.
  We convert to murre's world-to-camera OpenCV pose: ``R_w_cv = R_w_gl @ diag(1, -1, -1)``,
  ``cam_from_world = [R_w_cv^T | -R_w_cv^T c]`` with the centre ``c`` scaled by
  ``meters_per_asset_unit`` so poses, SfM points and GT depth are all in metres.
* **Intrinsics.** Hypersim's default camera has a 60 degree horizontal field of view and the principal
  point at the image centre: ``fx = fy = (W/2) / tan(30 deg)`` (886.81 px at 1024 wide).  When
  ``metadata_camera_parameters.csv`` is present, the scene's ``M_cam_from_uv`` (NDC ``(u, v, 1)`` ->
  OpenGL camera ray) gives ``fx = W / (2 m00)``, ``cx = W/2 (1 - m02/m00)``, ``fy = H / (2 m11)``,
  ``cy = H/2 (1 + m12/m11)``; scenes whose matrix is not of that form (VRay tilt-shift lenses) are not a
  pinhole camera and are skipped (``skip_non_pinhole``).
* **Depth.** ``depth_meters`` is the Euclidean distance to the camera centre along each pixel's ray; planar
  depth is ``z = distance / |((u - cx)/fx, (v - cy)/fy, 1)|`` at pixel centres ``(i + 0.5, j + 0.5)``.
  NaN (no surface) becomes invalid.
* **Tone mapping** (the dataset's ``scene_generate_images_tonemap.py``): brightness ``0.3 R + 0.59 G +
  0.11 B`` over valid pixels (``render_entity_id != -1`` when that file exists); scale so the 90th
  percentile maps to ``0.8 ** 2.2`` before the gamma, i.e. ``0.8`` after it (scale 0 if the percentile is
  below 1e-4); ``rgb = clip((scale * rgb) ** (1 / 2.2), 0, 1)``.

Split files (``data/splits/hypersim_*.txt``): one entry per line, either ``@official:<partition>`` (every
public-release frame of that partition of ``metadata_images_split_scene_v1.csv``), a scene name (all its
frames), ``<scene> <cam_XX>`` or ``<scene> <cam_XX> <frame_id>``; lines starting with ``-`` exclude.

Sparse points come from ``prepare()``: per scene it writes a murre scene folder
``PREP/<scene>/images/cam_XX/frame.NNNN.png`` (tone-mapped) + ``sparse/0`` (the known cameras, in metres)
and runs the foundation SfM in triangulation mode, so points land in ``PREP/<scene>/murre/sparse``.
"""
from __future__ import annotations

import csv
import json
import logging
import re
import shutil
from functools import lru_cache
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from murre.datasets.base import MISSING_SCENES, DataError, FrameRef, FrameSource, SampleError, check_missing_scenes, read_split_file
from murre.datasets.scene_folder import PREP_FILE, prep_fingerprint, prepare_scene
from murre.depth.sparse import ViewPoints, load_view_points, sparse_path
from murre.scene import KnownView, write_known_model

__all__ = ["HypersimSource", "hypersim_tonemap", "distance_to_planar", "hypersim_intrinsics",
           "hypersim_cam_from_world", "read_hdf5", "HYPERSIM_WIDTH", "HYPERSIM_HEIGHT", "HYPERSIM_FOV_X_DEG"]

log = logging.getLogger(__name__)

HYPERSIM_WIDTH, HYPERSIM_HEIGHT = 1024, 768
HYPERSIM_FOV_X_DEG = 60.0
SPLIT_CSV = "metadata_images_split_scene_v1.csv"
CAMERA_CSV = "metadata_camera_parameters.csv"
GAMMA = 1.0 / 2.2
PERCENTILE = 90
BRIGHTNESS_TARGET = 0.8
_FRAME_RE = re.compile(r"^frame\.(\d+)\.color\.hdf5$")


def read_hdf5(path: Path | str, key: str = "dataset") -> np.ndarray:
    import h5py

    with h5py.File(str(path), "r") as f:
        if key not in f:
            raise KeyError(f"{path}: no HDF5 dataset {key!r} (found {list(f.keys())})")
        return f[key][()]


def hypersim_tonemap(rgb: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Linear HDR (H, W, 3) -> display RGB float32 in [0, 1] (Hypersim's published tone map)."""
    rgb = np.nan_to_num(np.asarray(rgb, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    if valid is None:
        valid = np.ones(rgb.shape[:2], bool)
    if not valid.any():
        scale = 1.0
    else:
        brightness = 0.3 * rgb[..., 0] + 0.59 * rgb[..., 1] + 0.11 * rgb[..., 2]
        p = float(np.percentile(brightness[valid], PERCENTILE))
        scale = 0.0 if p < 1e-4 else (BRIGHTNESS_TARGET ** (1.0 / GAMMA)) / p
    return np.clip(np.power(np.maximum(scale * rgb, 0.0), GAMMA), 0.0, 1.0).astype(np.float32)


def hypersim_intrinsics(width: int = HYPERSIM_WIDTH, height: int = HYPERSIM_HEIGHT,
                        m_cam_from_uv: np.ndarray | None = None, tol: float = 1e-6) -> np.ndarray | None:
    """3x3 K in COLMAP's pixel convention; None when ``m_cam_from_uv`` is not a pinhole camera."""
    if m_cam_from_uv is None:
        f = (width / 2.0) / np.tan(np.deg2rad(HYPERSIM_FOV_X_DEG) / 2.0)
        return np.array([[f, 0, width / 2.0], [0, f, height / 2.0], [0, 0, 1.0]])
    M = np.asarray(m_cam_from_uv, np.float64)
    if abs(M[2, 2]) < tol:
        return None
    M = M / -M[2, 2]  # normalise so the ray's z (OpenGL) is -1
    if max(abs(M[0, 1]), abs(M[1, 0]), abs(M[2, 0]), abs(M[2, 1])) > tol or M[0, 0] <= 0 or M[1, 1] <= 0:
        return None
    a, c, b, d = M[0, 0], M[0, 2], M[1, 1], M[1, 2]
    return np.array([[width / (2 * a), 0, width / 2 * (1 - c / a)],
                     [0, height / (2 * b), height / 2 * (1 + d / b)],
                     [0, 0, 1.0]])


def distance_to_planar(distance: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Per-pixel distance to the camera centre -> planar depth (camera z); non-finite -> 0."""
    H, W = distance.shape
    u = (np.arange(W) + 0.5 - K[0, 2]) / K[0, 0]
    v = (np.arange(H) + 0.5 - K[1, 2]) / K[1, 1]
    norm = np.sqrt(u[None, :] ** 2 + v[:, None] ** 2 + 1.0)
    d = np.asarray(distance, np.float32)
    z = d / norm.astype(np.float32)
    return np.where(np.isfinite(z) & (z > 0), z, 0.0).astype(np.float32)


def hypersim_cam_from_world(position: np.ndarray, orientation: np.ndarray, meters_per_asset_unit: float) -> np.ndarray:
    """3x4 OpenCV world-to-camera pose (metres) from a Hypersim keyframe (asset units, OpenGL axes)."""
    R_gl = np.asarray(orientation, np.float64)
    R_cv = R_gl @ np.diag([1.0, -1.0, -1.0])
    c = np.asarray(position, np.float64) * float(meters_per_asset_unit)
    R = R_cv.T
    return np.concatenate([R, (-R @ c)[:, None]], axis=1)


def _read_scene_metadata(scene_dir: Path) -> dict[str, str]:
    path = scene_dir / "_detail" / "metadata_scene.csv"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: Hypersim scene metadata not found")
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows or [c.strip() for c in rows[0][:2]] != ["parameter_name", "parameter_value"]:
        raise ValueError(f"{path}: expected a 'parameter_name,parameter_value' header")
    return {r[0].strip(): r[1].strip() for r in rows[1:] if len(r) >= 2}


class HypersimSource(FrameSource):
    """Hypersim frames.  ``root``: the dataset folder; ``prepared_root``: where ``prepare()`` writes the
    per-scene SfM folders; ``split_file``: see the module docstring (default: every scene under ``root``).
    ``split_csv`` / ``camera_csv``: official metadata files (default: looked up in ``root``)."""

    name = "hypersim"
    gt_scale = "none"  # triangulated from the metric cameras: SfM and GT share units (metres)

    def __init__(self, root, prepared_root, split_file=None, split_csv=None, camera_csv=None,
                 skip_non_pinhole: bool = True, sfm: dict | None = None, name: str = "hypersim",
                 require_points: bool = True, keep_prepared_images: bool = False, missing_scenes: str = "error"):
        super().__init__()
        if missing_scenes not in MISSING_SCENES:
            raise DataError(f"{name}: missing_scenes must be one of {MISSING_SCENES}, got {missing_scenes!r}")
        self.missing_scenes = missing_scenes
        self.root = Path(root)
        self.prepared_root = Path(prepared_root)
        self.split_file = split_file
        self.split_csv = Path(split_csv) if split_csv else self.root / SPLIT_CSV
        self.camera_csv = Path(camera_csv) if camera_csv else self.root / CAMERA_CSV
        self.skip_non_pinhole = skip_non_pinhole
        self.sfm = dict(sfm or {})
        self.name = name
        self.require_points = require_points
        self.keep_prepared_images = keep_prepared_images
        self._K: dict[str, np.ndarray | None] = {}
        self._sizes: dict[str, tuple[int, int]] = {}

    # -- metadata -----------------------------------------------------------------------------
    def image_size(self, scene: str) -> tuple[int, int]:
        """(width, height) of the scene's images, from the first colour file's HDF5 shape (1024x768 in
        the released data)."""
        if scene not in self._sizes:
            import h5py

            files = sorted((self.root / scene / "images").glob("scene_cam_*_final_hdf5/frame.*.color.hdf5"))
            if not files:
                return HYPERSIM_WIDTH, HYPERSIM_HEIGHT
            with h5py.File(str(files[0]), "r") as f:
                shape = f["dataset"].shape
            self._sizes[scene] = (int(shape[1]), int(shape[0]))
        return self._sizes[scene]

    def intrinsics(self, scene: str) -> np.ndarray | None:
        """K of the scene's camera (None: not a pinhole camera)."""
        if scene not in self._K:
            mats = _camera_table(str(self.camera_csv)) if self.camera_csv.is_file() else {}
            W, H = self.image_size(scene)
            self._K[scene] = hypersim_intrinsics(W, H, mats.get(scene))
        return self._K[scene]

    def _official(self, partition: str) -> list[tuple[str, str, int]]:
        if not self.split_csv.is_file():
            raise DataError(f"{self.split_csv}: the official split file is needed for '@official:{partition}' "
                                    f"(download it from the Hypersim repository, evermotion_dataset/analysis/)")
        out = []
        with open(self.split_csv, newline="") as f:
            for row in csv.DictReader(f):
                if row["split_partition_name"].strip() != partition:
                    continue
                if row["included_in_public_release"].strip().lower() not in ("true", "1"):
                    continue
                out.append((row["scene_name"].strip(), row["camera_name"].strip(), int(row["frame_id"])))
        return out

    def _scene_frames(self, scene: str, cam: str | None = None) -> list[tuple[str, str, int]]:
        img = self.root / scene / "images"
        out = []
        if not img.is_dir():
            return out
        for d in sorted(img.glob("scene_cam_*_final_hdf5")):
            c = d.name[len("scene_"):-len("_final_hdf5")]
            if cam is not None and c != cam:
                continue
            for p in sorted(d.iterdir()):
                m = _FRAME_RE.match(p.name)
                if m:
                    out.append((scene, c, int(m.group(1))))
        return out

    def selected(self) -> list[tuple[str, str, int]]:
        """(scene, camera, frame_id) triples of the split, sorted and de-duplicated (files not checked)."""
        if self.split_file is None:
            rows = [[p.name] for p in sorted(self.root.glob("ai_*_*")) if p.is_dir()]
        else:
            rows = read_split_file(self.split_file)
        include: list[tuple[str, str, int]] = []
        exclude: set = set()
        if self.split_file is not None and not self.root.is_dir():
            raise DataError(f"{self.root}: Hypersim folder does not exist (paths.hypersim / $HYPERSIM_ROOT)")
        named = sorted({r[0].lstrip("-") for r in rows if not r[0].lstrip("-").startswith("@")})
        check_missing_scenes("hypersim", [n for n in named if not (self.root / n).is_dir()], self.root,
                             self.missing_scenes)
        for row in rows:
            neg = row[0].startswith("-")
            tok = [row[0].lstrip("-")] + row[1:]
            if tok[0].startswith("@official:"):
                items = self._official(tok[0].split(":", 1)[1])
            elif len(tok) == 1:
                items = [("scene", tok[0])]
            elif len(tok) == 2:
                items = [("cam", tok[0], tok[1])]
            else:
                items = [(tok[0], tok[1], int(tok[2]))]
            if neg:
                exclude.update(items)
                continue
            for it in items:
                if it[0] == "scene":
                    include.extend(self._scene_frames(it[1]))
                elif it[0] == "cam":
                    include.extend(self._scene_frames(it[1], it[2]))
                else:
                    include.append(it)

        def excluded(t):
            return t in exclude or ("scene", t[0]) in exclude or ("cam", t[0], t[1]) in exclude

        return sorted({t for t in include if not excluded(t)})

    # -- paths ----------------------------------------------------------------------------------
    def color_path(self, scene: str, cam: str, frame: int) -> Path:
        return self.root / scene / "images" / f"scene_{cam}_final_hdf5" / f"frame.{frame:04d}.color.hdf5"

    def depth_path(self, scene: str, cam: str, frame: int) -> Path:
        return self.root / scene / "images" / f"scene_{cam}_geometry_hdf5" / f"frame.{frame:04d}.depth_meters.hdf5"

    def entity_path(self, scene: str, cam: str, frame: int) -> Path:
        return self.root / scene / "images" / f"scene_{cam}_geometry_hdf5" / f"frame.{frame:04d}.render_entity_id.hdf5"

    @staticmethod
    def image_name(cam: str, frame: int) -> str:
        return f"{cam}/frame.{frame:04d}.png"

    def prepared_scene(self, scene: str) -> Path:
        return self.prepared_root / scene

    # -- frames -----------------------------------------------------------------------------------
    def list_frames(self) -> list[FrameRef]:
        frames, skipped = [], set()
        for scene, cam, fid in self.selected():
            if self.intrinsics(scene) is None:
                if self.skip_non_pinhole:
                    skipped.add(scene)
                    continue
            if not self.color_path(scene, cam, fid).is_file() or not self.depth_path(scene, cam, fid).is_file():
                continue
            name = self.image_name(cam, fid)
            if self.require_points and not sparse_path(self.prepared_scene(scene) / "murre", name).is_file():
                continue
            frames.append(FrameRef(scene, name, (cam, fid)))
        if skipped:
            log.info("hypersim: skipped %d scene(s) with a non-pinhole (tilt-shift) camera", len(skipped))
        return frames

    def load_image(self, frame: FrameRef) -> np.ndarray:
        cam, fid = frame.extra
        return self._tonemapped(frame.scene, cam, fid)

    def _tonemapped(self, scene: str, cam: str, fid: int) -> np.ndarray:
        rgb = read_hdf5(self.color_path(scene, cam, fid))
        ent = self.entity_path(scene, cam, fid)
        valid = read_hdf5(ent) != -1 if ent.is_file() else None
        return hypersim_tonemap(rgb, valid)

    def load_depth(self, frame: FrameRef) -> np.ndarray:
        cam, fid = frame.extra
        K = self.intrinsics(frame.scene)
        if K is None:
            raise SampleError(f"{frame.scene}: not a pinhole camera (tilt-shift); cannot convert its depth")
        dist = read_hdf5(self.depth_path(frame.scene, cam, fid)).astype(np.float32)
        return distance_to_planar(dist, K)

    def load_points(self, frame: FrameRef) -> ViewPoints | None:
        p = sparse_path(self.prepared_scene(frame.scene) / "murre", frame.name)
        return load_view_points(p) if p.is_file() else None

    def known_views(self, scene: str, frames: Sequence[tuple[str, int]]):
        """murre KnownViews (metres, OpenCV) of ``frames`` [(cam, frame_id)] of one scene."""

        meta = _read_scene_metadata(self.root / scene)
        if "meters_per_asset_unit" not in meta:
            raise ValueError(f"{self.root / scene}: metadata_scene.csv has no meters_per_asset_unit")
        mpu = float(meta["meters_per_asset_unit"])
        K = self.intrinsics(scene)
        if K is None:
            raise ValueError(f"{scene}: not a pinhole camera (tilt-shift)")
        views, cache = [], {}
        for cam, fid in frames:
            if cam not in cache:
                d = self.root / scene / "_detail" / cam
                cache[cam] = (read_hdf5(d / "camera_keyframe_positions.hdf5"),
                              read_hdf5(d / "camera_keyframe_orientations.hdf5"))
            pos, ori = cache[cam]
            if fid >= len(pos):
                raise ValueError(f"{scene}/{cam}: frame {fid} has no camera keyframe ({len(pos)} keyframes)")
            W, H = self.image_size(scene)
            views.append(KnownView(name=self.image_name(cam, fid), width=W, height=H,
                                   K=K.copy(), cam_from_world=hypersim_cam_from_world(pos[fid], ori[fid], mpu)))
        return views

    # -- preparation ------------------------------------------------------------------------------
    def prepare(self, log: Callable[[str], None] = print, force: bool = False, shard: tuple[int, int] = (0, 1)) -> dict:
        """Per scene: tone-mapped PNGs + known cameras -> triangulation (resumable)."""
        import cv2

        by_scene: dict[str, list[tuple[str, int]]] = {}
        for scene, cam, fid in self.selected():
            if self.color_path(scene, cam, fid).is_file():
                by_scene.setdefault(scene, []).append((cam, fid))
        stats = {"done": 0, "cached": 0, "failed": 0, "skipped": 0}
        for i, (scene, frames) in enumerate(sorted(by_scene.items())):
            if i % shard[1] != shard[0]:
                continue
            if self.intrinsics(scene) is None and self.skip_non_pinhole:
                log(f"[prepare] {scene}: non-pinhole (tilt-shift) camera, skipped")
                stats["skipped"] += 1
                continue
            sd = self.prepared_scene(scene)
            opts = {**self.sfm, "use_known_poses": True}
            if not force and _prep_up_to_date(sd, opts):
                stats["cached"] += 1
                continue
            try:
                views = self.known_views(scene, frames)
            except (ValueError, KeyError, FileNotFoundError) as e:
                log(f"[prepare] {scene}: {e}")
                stats["failed"] += 1
                continue
            (sd / "images").mkdir(parents=True, exist_ok=True)
            for v, (cam, fid) in zip(views, frames):
                out = sd / "images" / v.name
                if not out.is_file():
                    out.parent.mkdir(parents=True, exist_ok=True)
                    img = (self._tonemapped(scene, cam, fid) * 255.0 + 0.5).astype(np.uint8)
                    cv2.imwrite(str(out), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            write_known_model(sd, views)
            doc = prepare_scene(sd, opts, sd / "murre", force=force, log=log)
            stats[doc["status"] if doc["status"] != "cached" else "done"] += 1
            if not self.keep_prepared_images and doc["status"] == "done":
                shutil.rmtree(sd / "images", ignore_errors=True)
        self.refresh()
        return stats


def _prep_up_to_date(scene_dir: Path, sfm_options: dict) -> bool:

    p = scene_dir / "murre" / PREP_FILE
    if not p.is_file():
        return False
    try:
        return json.loads(p.read_text()).get("fingerprint") == prep_fingerprint(sfm_options)
    except ValueError:
        return False


@lru_cache(maxsize=8)
def _camera_table(path: str) -> dict[str, np.ndarray]:
    out = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            try:
                out[row["scene_name"].strip()] = np.array(
                    [[float(row[f"M_cam_from_uv_{i}{j}"]) for j in range(3)] for i in range(3)])
            except (KeyError, ValueError):
                continue
    return out
