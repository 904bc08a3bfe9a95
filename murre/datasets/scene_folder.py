"""The project's own scene-folder format as a training source (what ``murre.scene.synthetic`` writes).

Per scene::

    SCENE/images/<name>             RGB images (any size; sub-folders allowed)
    SCENE/depth/<name stem>.npy     float32 (H, W) GT planar depth (camera z), 0 = invalid
    SCENE/sparse/0/                 optional COLMAP model of known cameras (then SfM triangulates)
    SCENE/murre/sparse/<name>.npz   per-view SfM points, written by ``prepare()`` (``murre.sfm.run_sfm``)
    SCENE/murre/prep.json           preparation marker (SfM summary, fingerprint)

``prepare()`` runs the foundation SfM per scene (triangulation from the known poses when ``sparse/0``
exists, mapping otherwise) and is resumable: a scene with an up-to-date marker is skipped, a failed scene
is recorded in ``murre/prep_failed.json`` and skipped until ``force``.  Frames without a points file are
left out of the frame list.  With known metric cameras GT and SfM share units (``gt_scale="none"``);
for scenes mapped without known poses use ``gt_scale="median"``.
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from murre.core.atomic import atomic_json, read_json
from murre.core.fingerprint import fingerprint as _fingerprint
from murre.datasets.base import MISSING_SCENES, DataError, FrameRef, FrameSource, check_missing_scenes, read_split_file
from murre.depth.sparse import ViewPoints, load_view_points, sparse_path
from murre.scene import SceneError, list_images
from murre.scene.images import read_rgb
from murre.sfm import SfmOptions, run_sfm

__all__ = ["SceneFolderSource", "prepare_scene", "prep_fingerprint", "PREP_FILE", "PREP_FAILED_FILE"]

PREP_FILE = "prep.json"
PREP_FAILED_FILE = "prep_failed.json"
PREP_VERSION = 2  # 2: the fingerprint covers every SfM option, defaults included (1 hashed the overrides only)


def prep_fingerprint(sfm_options: dict | None = None) -> str:
    """The fingerprint of a scene's preparation: every :class:`murre.sfm.SfmOptions` field as these options
    resolve it, *defaults included*, so that a change of a default (e.g. a new feature count) prepares the
    scene again instead of reusing the old triangulation.  A change of SfM's behaviour behind the same options
    must bump ``PREP_VERSION``."""

    return _fingerprint({"v": PREP_VERSION, "sfm": dataclasses.asdict(SfmOptions(**dict(sfm_options or {})))})


def prepare_scene(scene_dir: Path, sfm_options: dict | None = None, work_dir: Path | None = None,
                  force: bool = False, log: Callable[[str], None] = print) -> dict:
    """Run SfM for one scene folder once; returns the marker dict (``status``: done | failed | cached)."""

    scene_dir = Path(scene_dir)
    work = Path(work_dir) if work_dir is not None else scene_dir / "murre"
    marker, failed = work / PREP_FILE, work / PREP_FAILED_FILE
    opts = dict(sfm_options or {})
    fp = prep_fingerprint(opts)
    if not force:
        for path, status in ((marker, "cached"), (failed, "failed")):
            doc = read_json(path)
            if isinstance(doc, dict) and doc.get("fingerprint") == fp:
                return {**doc, "status": status}
    t0 = time.perf_counter()
    try:
        res = run_sfm(scene_dir, SfmOptions(**opts), work_dir=work, force=force, log=lambda s: None)
    except (SceneError, ValueError, RuntimeError) as e:
        doc = {"fingerprint": fp, "error": str(e).splitlines()[0] if str(e) else type(e).__name__,
               "scene": str(scene_dir)}
        atomic_json(failed, doc)
        if marker.exists():
            marker.unlink()
        log(f"[prepare] {scene_dir.name}: SfM failed: {doc['error']}")
        return {**doc, "status": "failed"}
    rec = res.summary.get("reconstruction", {})
    doc = {"fingerprint": fp, "scene": str(scene_dir), "seconds": round(time.perf_counter() - t0, 3),
           "undistorted": bool(res.summary.get("undistorted")), "mode": res.summary.get("mode"),
           "registered_images": rec.get("registered_images"), "total_images": rec.get("total_images"),
           "points3D": rec.get("points")}
    if doc["undistorted"]:
        log(f"[prepare] {scene_dir.name}: warning: SfM undistorted the images, so its points do not match the "
            f"original images the GT depth belongs to; use a pinhole camera model (sfm.camera_model=PINHOLE)")
    atomic_json(marker, doc)
    if failed.exists():
        failed.unlink()
    log(f"[prepare] {scene_dir.name}: {doc['registered_images']}/{doc['total_images']} images registered "
        f"({doc['seconds']:.1f} s)")
    return {**doc, "status": "done"}


class SceneFolderSource(FrameSource):
    """Scene folders under ``root`` (each a sub-folder with ``images/``; ``root`` itself if it has one).

    ``scenes``: scene names (relative to ``root``) or ``split_file`` with one scene per line; default:
    every sub-folder with ``images/``.  ``sfm``: :class:`murre.sfm.SfmOptions` fields for ``prepare()``.
    """

    def __init__(self, root, scenes: Sequence[str] | None = None, split_file=None, name: str = "scenes",
                 depth_dir: str = "depth", work_dir_name: str = "murre", gt_scale: str = "none",
                 sfm: dict | None = None, require_points: bool = True, missing_scenes: str = "error"):
        super().__init__()
        if missing_scenes not in MISSING_SCENES:
            raise DataError(f"{name}: missing_scenes must be one of {MISSING_SCENES}, got {missing_scenes!r}")
        self.missing_scenes = missing_scenes
        self.root = Path(root)
        self.name = name
        self.depth_dir = depth_dir
        self.work_dir_name = work_dir_name
        self.gt_scale = gt_scale
        self.sfm = dict(sfm or {})
        self.require_points = require_points
        if scenes is not None and split_file is not None:
            raise ValueError("give scenes or split_file, not both")
        self._scene_names = list(scenes) if scenes is not None else (
            [r[0] for r in read_split_file(split_file)] if split_file is not None else None)

    # -- scenes ---------------------------------------------------------------------------------
    def scene_dirs(self) -> list[Path]:
        if self._scene_names is not None:
            return [self.root / s for s in self._scene_names]
        if (self.root / "images").is_dir():
            return [self.root]
        if not self.root.is_dir():
            return []
        return sorted(p for p in self.root.iterdir() if (p / "images").is_dir())

    def work_dir(self, scene_dir: Path) -> Path:
        return scene_dir / self.work_dir_name

    def _scene_key(self, scene_dir: Path) -> str:
        try:
            return scene_dir.relative_to(self.root).as_posix() or "."
        except ValueError:
            return str(scene_dir)

    def _scene_dir(self, frame: FrameRef) -> Path:
        return self.root if frame.scene == "." else self.root / frame.scene

    def prepare(self, log: Callable[[str], None] = print, force: bool = False, shard: tuple[int, int] = (0, 1)) -> dict:
        stats = {"done": 0, "cached": 0, "failed": 0}
        for i, sd in enumerate(self.scene_dirs()):
            if i % shard[1] != shard[0]:
                continue
            if not (sd / "images").is_dir():
                log(f"[prepare] {sd}: no images/ folder, skipped")
                stats["failed"] += 1
                continue
            doc = prepare_scene(sd, self.sfm, self.work_dir(sd), force=force, log=log)
            stats[doc["status"]] += 1
        self.refresh()
        return stats

    # -- frames ---------------------------------------------------------------------------------
    def list_frames(self) -> list[FrameRef]:
        frames = []
        if self._scene_names is not None:
            if not self.root.is_dir():
                raise DataError(f"{self.root}: scene root does not exist (paths.scenes / $MURRE_SCENES)")
            check_missing_scenes(self.name, [s for s in self._scene_names if not (self.root / s / "images").is_dir()],
                                 self.root, self.missing_scenes)
        for sd in self.scene_dirs():
            if not (sd / "images").is_dir():
                continue
            key = self._scene_key(sd)
            work = self.work_dir(sd)
            for name in list_images(sd / "images"):
                if not self.depth_path(sd, name).is_file():
                    continue
                if self.require_points and not sparse_path(work, name).is_file():
                    continue
                frames.append(FrameRef(key, name))
        return frames

    def depth_path(self, scene_dir: Path, name: str) -> Path:
        return scene_dir / self.depth_dir / Path(name).with_suffix(".npy")

    def load_image(self, frame: FrameRef) -> np.ndarray:
        return read_rgb(self._scene_dir(frame) / "images" / frame.name)

    def load_depth(self, frame: FrameRef) -> np.ndarray:
        return np.load(self.depth_path(self._scene_dir(frame), frame.name)).astype(np.float32)

    def load_points(self, frame: FrameRef) -> ViewPoints | None:
        p = sparse_path(self.work_dir(self._scene_dir(frame)), frame.name)
        return load_view_points(p) if p.is_file() else None
