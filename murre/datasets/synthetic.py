"""Scenes from the project's synthetic generator as a training source (the CPU learning proof).

A split file lists one scene per line, ``<kind> <seed>`` (``kind`` = room | object), e.g.
``data/splits/tiny_synthetic_train.txt``.  ``prepare()`` renders each missing scene with
:func:`murre.scene.synthetic.generate_scene` (with its GT cameras written as ``sparse/0``) into
``root/<kind>_<seed>`` and runs the foundation SfM in triangulation mode from those cameras, exactly
as Hypersim is prepared; both steps are skipped when already done with the same settings.  Frames are
then read as scene folders (:class:`murre.datasets.scene_folder.SceneFolderSource`).
"""
from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Callable, Sequence

from murre.datasets.base import FrameRef, read_split_file
from murre.datasets.scene_folder import SceneFolderSource, prepare_scene
from murre.scene.synthetic import SyntheticSceneConfig, generate_scene

__all__ = ["SyntheticSource", "parse_synthetic_split"]


def parse_synthetic_split(path) -> list[tuple[str, int]]:
    out = []
    for row in read_split_file(path):
        if len(row) != 2 or row[0] not in ("room", "object") or not row[1].isdigit():
            raise ValueError(f"{path}: expected lines '<room|object> <seed>', got {' '.join(row)!r}")
        out.append((row[0], int(row[1])))
    return out


class SyntheticSource(SceneFolderSource):
    """Synthetic scenes rendered on demand.  ``scenes``: list of ``(kind, seed)`` or ``split_file``;
    ``width`` / ``height`` / ``num_views`` / ``generator``: :class:`murre.scene.synthetic.SyntheticSceneConfig`
    fields (``generator`` holds any further ones)."""

    def __init__(self, root, split_file=None, scenes: Sequence | None = None, name: str = "synthetic",
                 width: int = 256, height: int = 192, num_views: int = 8, generator: dict | None = None,
                 sfm: dict | None = None, require_points: bool = True):
        if (split_file is None) == (scenes is None):
            raise ValueError("give exactly one of split_file and scenes")
        specs = parse_synthetic_split(split_file) if split_file is not None else [(str(k), int(s)) for k, s in scenes]
        self.specs = specs
        self.width, self.height, self.num_views = int(width), int(height), int(num_views)
        self.generator = dict(generator or {})
        super().__init__(root, scenes=[self.scene_name(k, s) for k, s in specs], name=name,
                         gt_scale="none", sfm=sfm, require_points=require_points)

    @staticmethod
    def scene_name(kind: str, seed: int) -> str:
        return f"{kind}_{seed:04d}"

    def scene_config(self, kind: str, seed: int):
        return SyntheticSceneConfig(seed=seed, kind=kind, num_views=self.num_views, width=self.width,
                                    height=self.height, write_known_cameras=True, **self.generator)

    def _is_generated(self, scene_dir: Path, cfg) -> bool:
        cams = scene_dir / "cameras.json"
        if not cams.is_file() or not (scene_dir / "sparse" / "0").is_dir():
            return False
        try:
            stored = json.loads(cams.read_text()).get("config", {})
        except json.JSONDecodeError:
            return False
        want = json.loads(json.dumps(asdict(cfg), default=list))
        return all(stored.get(k) == v for k, v in want.items())

    def prepare(self, log: Callable[[str], None] = print, force: bool = False, shard: tuple[int, int] = (0, 1)) -> dict:
        stats = {"generated": 0, "done": 0, "cached": 0, "failed": 0}
        self.root.mkdir(parents=True, exist_ok=True)
        for i, (kind, seed) in enumerate(self.specs):
            if i % shard[1] != shard[0]:
                continue
            sd = self.root / self.scene_name(kind, seed)
            cfg = self.scene_config(kind, seed)
            regenerated = False
            if force or not self._is_generated(sd, cfg):
                log(f"[prepare] rendering synthetic {kind} scene seed={seed} ({self.width}x{self.height}, "
                    f"{self.num_views} views)")
                generate_scene(sd, cfg)
                stats["generated"] += 1
                regenerated = True
            doc = prepare_scene(sd, self.sfm, self.work_dir(sd), force=force or regenerated, log=log)
            stats[doc["status"]] += 1
        self.refresh()
        return stats

    def list_frames(self) -> list[FrameRef]:
        return super().list_frames()
