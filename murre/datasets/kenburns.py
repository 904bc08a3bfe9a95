"""3D Ken Burns (Niklaus et al., TOG 2019) in its published layout.

Layout of the released zips (``<scene>-<mode>.zip`` and ``<scene>-<mode>-depth.zip`` unpacked side by
side in ``ROOT``; 23 scenes x {flying, walking})::

    ROOT/asdf-flying/00001-tl-image.png       512x512 RGB, four views per sample: tl, tr, bl, br
    ROOT/asdf-flying/00001-meta.json          {"intSample": 1, "fltFov": 84.5...}  field of view in degrees
    ROOT/asdf-flying-depth/00001-tl-depth.exr GT depth (one float channel)

Assumptions (stated in ``docs/training.md``): the EXR holds *planar* depth (camera z) in the renderer's
units; non-finite values (and, when ``invalid_above`` is set, values above it) are invalid; ``fltFov`` is
the field of view of the (square) image with the principal point at the centre and no distortion (the
dataset author's description, issue #39).  The dataset has no camera poses, so -- as in the paper --
cameras and points come from a full SfM run per sequence (``prepare()``: mapping with a pinhole camera
per image, since the field of view changes from sample to sample); its scale is arbitrary, so each view's
GT depth is brought to the SfM scale by the median ratio over its points (``gt_scale="median"``).

``prepare()`` writes ``PREP/<seq>/images`` as a symbolic link to ``ROOT/<seq>`` (nothing is copied) and
runs :func:`murre.sfm.run_sfm` with ``WORK = PREP/<seq>/murre``; sequences where SfM fails are recorded
and left out (the paper kept 12 of the 46 sequences; ``min_registered_fraction`` drops weak ones).
"""
from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from murre.datasets.base import MISSING_SCENES, DataError, FrameRef, FrameSource, check_missing_scenes, read_split_file
from murre.datasets.exr import read_exr_channel
from murre.datasets.scene_folder import PREP_FILE, prepare_scene
from murre.depth.sparse import ViewPoints, load_view_points, sparse_path
from murre.scene.images import read_rgb

__all__ = ["KenBurnsSource", "KENBURNS_VIEWS", "KENBURNS_DEFAULT_SFM", "kenburns_intrinsics"]

KENBURNS_VIEWS = ("tl", "tr", "bl", "br")
KENBURNS_DEFAULT_SFM = {"camera_model": "SIMPLE_PINHOLE", "camera_mode": "per_image", "matcher": "sequential",
                        "use_known_poses": False}
_IMAGE_RE = re.compile(r"^(\d+)-(tl|tr|bl|br)-image\.png$")


def kenburns_intrinsics(fov_deg: float, width: int, height: int) -> np.ndarray:
    """K (COLMAP pixel convention) from ``fltFov`` over the larger image side, centred principal point."""
    f = 0.5 * max(width, height) / np.tan(np.deg2rad(fov_deg) / 2.0)
    return np.array([[f, 0, width / 2.0], [0, f, height / 2.0], [0, 0, 1.0]])


class KenBurnsSource(FrameSource):
    """``root``: the unpacked dataset; ``prepared_root``: SfM work folders; ``split_file``: sequence names
    (``data/splits/kenburns_train.txt``) or ``sequences``; ``views``: which of tl / tr / bl / br to use."""

    name = "kenburns"
    gt_scale = "median"

    def __init__(self, root, prepared_root, split_file=None, sequences: Sequence[str] | None = None,
                 views: Sequence[str] = KENBURNS_VIEWS, sfm: dict | None = None, invalid_above: float | None = None,
                 min_registered_fraction: float = 0.0, name: str = "kenburns", require_points: bool = True,
                 missing_scenes: str = "error"):
        super().__init__()
        if missing_scenes not in MISSING_SCENES:
            raise DataError(f"{name}: missing_scenes must be one of {MISSING_SCENES}, got {missing_scenes!r}")
        self.missing_scenes = missing_scenes
        self.root = Path(root)
        self.prepared_root = Path(prepared_root)
        if split_file is not None and sequences is not None:
            raise ValueError("give split_file or sequences, not both")
        self._sequences = list(sequences) if sequences is not None else (
            [r[0] for r in read_split_file(split_file)] if split_file is not None else None)
        bad = set(views) - set(KENBURNS_VIEWS)
        if bad:
            raise ValueError(f"views must be among {KENBURNS_VIEWS}, got {sorted(bad)}")
        self.views = tuple(views)
        self.sfm = {**KENBURNS_DEFAULT_SFM, **(sfm or {})}
        self.invalid_above = invalid_above
        self.min_registered_fraction = float(min_registered_fraction)
        self.name = name
        self.require_points = require_points

    def sequences(self) -> list[str]:
        if self._sequences is not None:
            return self._sequences
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir()
                      if p.is_dir() and not p.name.endswith(("-depth", "-normal")))

    def image_path(self, seq: str, name: str) -> Path:
        return self.root / seq / name

    def depth_path(self, seq: str, name: str) -> Path:
        m = _IMAGE_RE.match(name)
        if m is None:
            raise ValueError(f"{seq}/{name}: not a 3D Ken Burns image name (NNNNN-<view>-image.png)")
        return self.root / f"{seq}-depth" / f"{m.group(1)}-{m.group(2)}-depth.exr"

    def meta_path(self, seq: str, name: str) -> Path:
        return self.root / seq / f"{_IMAGE_RE.match(name).group(1)}-meta.json"

    def fov(self, seq: str, name: str) -> float:
        return float(json.loads(self.meta_path(seq, name).read_text())["fltFov"])

    def work_dir(self, seq: str) -> Path:
        return self.prepared_root / seq / "murre"

    def _usable(self, seq: str) -> bool:
        if self.min_registered_fraction <= 0:
            return True
        p = self.work_dir(seq) / PREP_FILE
        if not p.is_file():
            return not self.require_points
        doc = json.loads(p.read_text())
        total = doc.get("total_images") or 0
        return total > 0 and (doc.get("registered_images") or 0) / total >= self.min_registered_fraction

    def list_frames(self) -> list[FrameRef]:
        frames = []
        if self._sequences is not None:
            if not self.root.is_dir():
                raise DataError(f"{self.root}: 3D Ken Burns folder does not exist (paths.kenburns / $KENBURNS_ROOT)")
            check_missing_scenes("3D Ken Burns", [q for q in self._sequences if not (self.root / q).is_dir()],
                                 self.root, self.missing_scenes)
        for seq in self.sequences():
            d = self.root / seq
            if not d.is_dir() or not self._usable(seq):
                continue
            work = self.work_dir(seq)
            for p in sorted(d.iterdir()):
                m = _IMAGE_RE.match(p.name)
                if m is None or m.group(2) not in self.views:
                    continue
                if not self.depth_path(seq, p.name).is_file():
                    continue
                if self.require_points and not sparse_path(work, p.name).is_file():
                    continue
                frames.append(FrameRef(seq, p.name))
        return frames

    def load_image(self, frame: FrameRef) -> np.ndarray:
        return read_rgb(self.image_path(frame.scene, frame.name))

    def load_depth(self, frame: FrameRef) -> np.ndarray:
        d = read_exr_channel(self.depth_path(frame.scene, frame.name))
        ok = np.isfinite(d) & (d > 0)
        if self.invalid_above is not None:
            ok &= d <= self.invalid_above
        return np.where(ok, d, 0.0).astype(np.float32)

    def load_points(self, frame: FrameRef) -> ViewPoints | None:
        p = sparse_path(self.work_dir(frame.scene), frame.name)
        return load_view_points(p) if p.is_file() else None

    def prepare(self, log: Callable[[str], None] = print, force: bool = False, shard: tuple[int, int] = (0, 1)) -> dict:
        stats = {"done": 0, "cached": 0, "failed": 0}
        for i, seq in enumerate(self.sequences()):
            if i % shard[1] != shard[0]:
                continue
            src = self.root / seq
            if not src.is_dir():
                log(f"[prepare] {src}: sequence folder not found, skipped")
                stats["failed"] += 1
                continue
            sd = self.prepared_root / seq
            sd.mkdir(parents=True, exist_ok=True)
            link = sd / "images"
            if not link.exists():
                os.symlink(src.resolve(), link, target_is_directory=True)
            doc = prepare_scene(sd, self.sfm, self.work_dir(seq), force=force, log=log)
            stats[doc["status"]] += 1
        self.refresh()
        return stats
