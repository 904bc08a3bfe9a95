"""What every benchmark driver shares: a scene of a benchmark (:class:`SceneSpec`), config look-ups and the
path templates of the benchmarks' configs (:mod:`murre.benchmarks.config`).  Each benchmark module (:mod:`murre.benchmarks.dtu`, ...)
defines ``specs(cfg, keys)``, ``score(cfg, spec, pred, ctx)`` and ``views(cfg, spec)`` on top of these;
:mod:`murre.benchmarks.harness` drives them."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from murre.evaluation.common import EvaluationError

__all__ = ["SceneSpec", "config_get", "fill_template", "gt_root", "geometry_file"]


@dataclass
class SceneSpec:
    key: str  # the name in the config's scene list
    label: str  # the paper's row name
    data_dir: Path
    extra: dict = field(default_factory=dict)


def config_get(d, dotted: str, default=None):
    """``d['a']['b']`` for ``dotted='a.b'`` (``OmegaConf.select``; ``d`` a plain mapping or a DictConfig), or
    ``default`` when a level is missing."""
    cfg = d if isinstance(d, DictConfig) else OmegaConf.create(d)
    try:
        value = OmegaConf.select(cfg, dotted, default=default)
    except OmegaConfBaseException:  # a level that is not a mapping
        return default
    return OmegaConf.to_container(value) if isinstance(value, (DictConfig, ListConfig)) else value


def fill_template(template: str, **kw) -> str:
    """``template.format(**kw)``; an unknown field is an :class:`EvaluationError`."""
    try:
        return str(template).format(**kw)
    except KeyError as e:
        raise EvaluationError(f"template {template!r}: unknown field {e}") from None


def gt_root(cfg: dict) -> Path:
    """The benchmark's ground-truth folder (``gt_root``, else ``benchmark.default_gt_root``)."""
    g = cfg["gt_root"] or cfg["benchmark"]["default_gt_root"]
    if not g:
        raise EvaluationError("gt_root is not set")
    return Path(fill_template(g, data_root=cfg["data_root"]))


def geometry_file(cfg: dict, pred: Path) -> Path:
    """The geometry file to score: ``pred`` itself, or ``mesh.ply`` / ``points.ply`` in it."""
    if pred.suffix.lower() in (".ply", ".obj", ".stl", ".off", ".pcd", ".xyz"):
        return pred
    g = cfg["benchmark"]["geometry"]
    name = {"mesh": "mesh.ply", "points": "points.ply"}.get(g, g)
    return pred / name
