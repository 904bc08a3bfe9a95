"""What every benchmark driver shares: a scene of a benchmark (:class:`SceneSpec`), config look-ups and the
path templates of ``configs/benchmark/*.yaml``.  Each benchmark module (:mod:`murre.benchmarks.dtu`, ...)
defines ``specs(cfg, keys)``, ``score(cfg, spec, pred, ctx)`` and ``views(cfg, spec)`` on top of these;
:mod:`murre.benchmarks.harness` drives them."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from murre.evaluation.common import EvaluationError

__all__ = ["SceneSpec", "config_get", "fill_template", "gt_root", "geometry_file"]


@dataclass
class SceneSpec:
    key: str  # the name in the config's scene list
    label: str  # the paper's row name
    data_dir: Path
    extra: dict = field(default_factory=dict)


def config_get(d: dict, dotted: str, default=None):
    """``d['a']['b']`` for ``dotted='a.b'``, or ``default`` when a level is missing."""
    cur: Any = d
    for part in dotted.split("."):
        if not isinstance(cur, dict) or part not in cur:
            return default
        cur = cur[part]
    return cur


def fill_template(template: str, **kw) -> str:
    """``template.format(**kw)``; an unknown field is an :class:`EvaluationError`."""
    try:
        return str(template).format(**kw)
    except KeyError as e:
        raise EvaluationError(f"template {template!r}: unknown field {e}") from None


def gt_root(cfg: dict) -> Path:
    """The benchmark's ground-truth folder (``gt_root``, else ``benchmark.default_gt_root``)."""
    g = cfg.get("gt_root") or config_get(cfg, "benchmark.default_gt_root")
    if not g:
        raise EvaluationError("gt_root is not set")
    return Path(fill_template(g, data_root=cfg["data_root"]))


def geometry_file(cfg: dict, pred: Path) -> Path:
    """The geometry file to score: ``pred`` itself, or ``mesh.ply`` / ``points.ply`` in it."""
    if pred.suffix.lower() in (".ply", ".obj", ".stl", ".off", ".pcd", ".xyz"):
        return pred
    g = cfg["benchmark"].get("geometry", "mesh")
    name = {"mesh": "mesh.ply", "points": "points.ply"}.get(g, g)
    return pred / name
