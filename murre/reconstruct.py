"""End-to-end reconstruction of a scene folder, stage by stage, cached and resumable.

    images -> SfM -> sparse depth -> depth (+ alignment) -> fusion -> evaluation -> report

``reconstruct(scene, cfg)`` runs (or reuses) every stage in the work folder ``WORK`` (default
``SCENE/murre``)::

    WORK/sfm/, WORK/sparse/       SfM and per-view points (murre.sfm, its own per-stage cache)
    WORK/depth/<name>.npy ...     per-view depth in SfM units (+ .json sidecar: settings, fingerprint)
    WORK/mesh.ply, points.ply     fused geometry in the scene's (SfM) coordinates
    WORK/metrics.json             metrics against the scene's ground truth, when it has some
    WORK/report.html              the report (+ report_files/)
    WORK/run.json                 config, versions, per-stage fingerprints and timings
    WORK/reconstruct.log          the log of every run

Caching: each stage has a fingerprint of its inputs and options (chained: a change re-runs what
depends on it); a stage whose fingerprint and outputs are unchanged is reused.  The depth stage is
resumable per view: a view is finished when its JSON sidecar (written last) carries the current
fingerprint.  Every file is written to a temporary sibling and renamed into place, so nothing
half-written is ever read back; leftovers of a run that died are removed at the next start.

Depth sources: ``model.checkpoint=PATH`` runs the Murre pipeline (``murre.predict.pipeline_from_config``);
without a checkpoint the KNN-densified SfM depth baseline (:mod:`murre.baseline`) runs, and the log,
the summary and the report say so.  Under ``accelerate launch`` / ``torchrun`` the depth stage runs on every
rank (views split with accelerate's state, :mod:`murre.distributed`); rank 0 runs SfM before and fusion
after the ranks' two meeting points, where an error on any rank stops every rank with one line naming it
(``depth.barrier_timeout_s`` bounds the wait for a lost process).  ``depth.num_processes > 1`` without a launcher spawns that many local processes that
run the same code (one GPU each when there are enough GPUs).

Configuration: ``configs/reconstruct.yaml`` (Hydra) or any mapping with the same keys;
:func:`load_config` composes it with overrides.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import socket
import sys
import time
import types
import typing
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence, Union

import numpy as np

from murre.baseline import BaselineOptions
from murre.evaluation.scene import EvaluationOptions
from murre.fusion.points import PointFusionOptions
from murre.fusion.tsdf import TsdfOptions
from murre.io.atomic import (OUTPUT_ERRNOS, OutputError, atomic_json, check_free_space, ensure_dir,
                             file_record, is_writable_dir, os_error_message, record_matches)
from murre.predict import DEFAULT_MAX_RESOLUTION
from murre.report import ReportOptions
from murre.scene import SceneError
from murre.sfm import SfmOptions

__all__ = ["reconstruct", "load_config", "options_from_config", "RunOptions", "DepthOptions", "FusionOptions",
           "ConditioningOptions", "ReconstructionResult", "ConfigError", "format_run_summary", "STAGES",
           "shard", "CONFIG_DIR", "fuse_work_dir", "BASELINE_NOTE", "GROUP_SCHEMAS", "register_configs"]

STAGES = ("sfm", "depth", "fusion", "evaluation", "report")
DEPTH_SOURCES = ("auto", "murre", "baseline")
FUSION_METHODS = ("both", "tsdf", "points")
CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
STATE_VERSION = 2  # 2: stage records carry their outputs' size/mtime/hash


class ConfigError(SceneError):
    """A configuration value or key is wrong (one line)."""


class DepthStageError(SceneError):
    """The depth stage failed (one line)."""


# ------------------------------------------------------------------------------------------ options
@dataclass
class DepthOptions:
    source: str = "auto"  # auto (murre when model.checkpoint is set, else baseline) | murre | baseline
    num_processes: int = 1  # >1 without a launcher: views split across spawned processes (one GPU each when available)
    min_points: int = 10  # views with fewer SfM points get no depth (both sources)
    max_resolution: int = DEFAULT_MAX_RESOLUTION  # longer side of a depth map (px); larger images are downscaled; 0: no cap
    barrier_timeout_s: float = 6 * 3600.0  # several processes: how long one waits for the others at a meeting point
    baseline: BaselineOptions = field(default_factory=BaselineOptions)

    def validate(self) -> None:
        if self.source not in DEPTH_SOURCES:
            raise ConfigError(f"depth.source must be one of {DEPTH_SOURCES}, got {self.source!r}")
        if self.num_processes < 1:
            raise ConfigError(f"depth.num_processes must be >= 1, got {self.num_processes}")
        if self.min_points < 1:
            raise ConfigError(f"depth.min_points must be >= 1, got {self.min_points}")
        if self.max_resolution < 0 or 0 < self.max_resolution < 16:
            raise ConfigError(f"depth.max_resolution must be 0 (no cap) or >= 16 px, got {self.max_resolution}")
        if not self.barrier_timeout_s > 0:
            raise ConfigError(f"depth.barrier_timeout_s must be > 0, got {self.barrier_timeout_s}")
        self.baseline.validate()


@dataclass
class FusionOptions:
    method: str = "both"  # both | tsdf (mesh.ply) | points (points.ply)
    neighbors: str = "shared_points"  # point fusion neighbours: shared_points (SfM covisibility) | distance
    max_resolution: int = DEFAULT_MAX_RESOLUTION  # depth maps with a longer side above this are read downscaled; 0: no cap
    tsdf: TsdfOptions = field(default_factory=TsdfOptions)
    points: PointFusionOptions = field(default_factory=PointFusionOptions)

    def validate(self) -> None:
        if self.method not in FUSION_METHODS:
            raise ConfigError(f"fusion.method must be one of {FUSION_METHODS}, got {self.method!r}")
        if self.neighbors not in ("shared_points", "distance"):
            raise ConfigError(f"fusion.neighbors must be shared_points or distance, got {self.neighbors!r}")
        if self.max_resolution < 0 or 0 < self.max_resolution < 16:
            raise ConfigError(f"fusion.max_resolution must be 0 (no cap) or >= 16 px, got {self.max_resolution}")
        self.tsdf.validate()
        self.points.validate()


@dataclass
class ConditioningOptions:
    knn_k: int | None = None  # overrides the checkpoint's knn_k (murre) and depth.baseline.knn_k
    use_distance: bool | None = None  # overrides the checkpoint's use_distance (murre)
    keep_near_outliers: bool | None = None  # overrides the checkpoint's keep_near_outliers and the baseline's


@dataclass
class RunOptions:
    scene: str | None = None
    work_dir: str | None = None
    force: Any = field(default_factory=list)  # stages to recompute (a list, or [all]; one stage name works too)
    progress: bool = True
    deterministic: bool = False  # byte-identical reruns: one SfM thread, deterministic torch algorithms
    sfm: SfmOptions = field(default_factory=SfmOptions)
    depth: DepthOptions = field(default_factory=DepthOptions)
    fusion: FusionOptions = field(default_factory=FusionOptions)
    evaluation: EvaluationOptions = field(default_factory=EvaluationOptions)
    report: ReportOptions = field(default_factory=ReportOptions)
    conditioning: ConditioningOptions = field(default_factory=ConditioningOptions)
    model: dict = field(default_factory=dict)  # the model group (configs/model/, murre.predict.validate_model_config)


_TYPE_WORDS = {bool: "true or false", int: "an integer", float: "a number", str: "a string", list: "a list",
               dict: "a mapping", type(None): "null"}


def _type_words(tp) -> str:
    if typing.get_origin(tp) in (Union, types.UnionType):
        return " or ".join(_type_words(a) for a in typing.get_args(tp))
    return _TYPE_WORDS.get(typing.get_origin(tp) or tp, getattr(tp, "__name__", str(tp)))


def _coerce(value, tp, key: str):
    """``value`` checked against the field's annotation ``tp`` (ints are accepted for floats, tuples for
    lists); raises ConfigError naming the key.  This is the one place config *types* are checked; each
    options class's ``validate()`` checks ranges and choices."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key)
            except ConfigError:
                pass
    elif tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif tp is str:
        if isinstance(value, str):
            return value
    elif (origin or tp) is list:
        if isinstance(value, (list, tuple)):
            return list(value)
    elif (origin or tp) is dict:
        if isinstance(value, Mapping):
            return dict(value)
    else:
        return value
    raise ConfigError(f"{key} must be {_type_words(tp)}, got {value!r}")


def _build(cls, data: Mapping | None, where: str):
    """Instantiate dataclass ``cls`` from a mapping, recursively; unknown keys and values of the wrong
    type raise ConfigError naming the key."""
    if data is not None and not isinstance(data, Mapping):
        raise ConfigError(f"{where or 'the config'} must be a mapping of options, got {data!r}")
    data = dict(data or {})
    names = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(f"unknown config key(s) {', '.join(f'{where}.{k}' if where else k for k in unknown)} "
                          f"(known: {', '.join(names)})")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    defaults = cls()
    for k, v in data.items():
        cur = getattr(defaults, k)
        key = f"{where}.{k}" if where else k
        if is_dataclass(cur):
            kwargs[k] = _build(type(cur), v, key)
        else:
            kwargs[k] = _coerce(v, hints.get(k, Any), key)
    return cls(**kwargs)


def _to_plain(cfg) -> dict:
    if cfg is None:
        return {}
    try:
        from omegaconf import DictConfig, OmegaConf

        if isinstance(cfg, DictConfig):
            return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]
    except ImportError:  # pragma: no cover
        pass
    if is_dataclass(cfg):
        return asdict(cfg)
    return json.loads(json.dumps(dict(cfg), default=str))


def options_from_config(cfg) -> RunOptions:
    """Strictly typed options from a composed config (DictConfig, dict or RunOptions)."""
    if isinstance(cfg, RunOptions):
        opts = cfg
    else:
        d = _to_plain(cfg)
        d.pop("hydra", None)
        model = d.pop("model", None) or {}
        opts = _build(RunOptions, d, "")
        opts.model = dict(model)
    force = opts.force
    if isinstance(force, str):
        force = [force]
    force = list(force or [])
    if "all" in force:
        force = list(STAGES)
    bad = sorted(set(force) - set(STAGES))
    if bad:
        raise ConfigError(f"force: unknown stage(s) {', '.join(bad)} (stages: {', '.join(STAGES)}, all)")
    opts.force = force
    try:
        for part in (opts.sfm, opts.depth, opts.fusion, opts.evaluation, opts.report):
            part.validate()
        from murre.predict import validate_model_config

        validate_model_config(opts.model)
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError(str(e)) from None
    return opts


# The schema of each config group: its ``default`` option is the dataclass's defaults, registered in Hydra's
# ConfigStore, so the group's YAML files under configs/ hold only what differs from the defaults
# (tests/test_config_schema.py walks them).  The nodes carry the dataclass's keys and default values but
# not its annotations: types are checked by :func:`_build`, which names the key in a one-line message
# (OmegaConf's own validation would stop ``hydra.main`` with a multi-line error before any murre code runs).
GROUP_SCHEMAS = {"sfm": SfmOptions, "depth": DepthOptions, "fusion": FusionOptions, "evaluation": EvaluationOptions,
                 "report": ReportOptions}


def register_configs() -> None:
    """Register every group's schema as ``<group>/default`` in Hydra's ConfigStore (idempotent); call it
    before Hydra composes ``configs/reconstruct.yaml`` (:func:`load_config` and scripts/reconstruct.py do)."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    top = {k: v for k, v in asdict(RunOptions()).items() if k not in GROUP_SCHEMAS}
    cs.store(name="reconstruct_schema", node=top)  # the top level (the first entry of reconstruct.yaml's defaults)
    for group, cls in GROUP_SCHEMAS.items():
        cs.store(group=group, name="default", node=asdict(cls()))


def options_from_argv(argv: Sequence[str], usage: str) -> tuple[Path, RunOptions]:
    """``(scene_dir, RunOptions)`` from a script's ``SCENE_DIR [key=value ...]``: reconstruct's config composed
    with the overrides, so scripts/fuse.py and scripts/run_sfm.py take reconstruct's keys and defaults (the one
    schema).  Raises :class:`ConfigError` (one line), ``usage`` naming the script's form."""
    argv = list(argv)
    scene = [a for a in argv if "=" not in a or Path(a).exists()]  # (a folder may have '=' in its name)
    if len(scene) != 1 or scene[0].startswith("-"):
        raise ConfigError(f"expected one scene folder and key=value overrides, got {' '.join(argv) or 'nothing'} "
                          f"({usage})")
    quoted = "'" + scene[0].replace("\\", "\\\\").replace("'", "\\'") + "'"
    try:
        cfg = load_config([a for a in argv if a not in scene] + [f"scene={quoted}"])
    except Exception as e:  # Hydra's override / composition errors
        raise ConfigError(str(e).splitlines()[0] if str(e) else type(e).__name__) from None
    return Path(scene[0]), options_from_config(cfg)


def load_config(overrides: Sequence[str] = (), config_dir: Path | str | None = None, config_name: str = "reconstruct"):
    """Compose ``configs/reconstruct.yaml`` with Hydra overrides (``["fusion=coarse", "depth.num_processes=2"]``)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    register_configs()
    config_dir = str(Path(config_dir or CONFIG_DIR).resolve())
    gh = GlobalHydra.instance()
    was = gh.is_initialized()
    if was:  # composing inside a running Hydra app (or a test that initialised one): do it aside
        saved = gh.hydra
        gh.clear()
    try:
        with initialize_config_dir(config_dir=config_dir, version_base=None):
            return compose(config_name=config_name, overrides=list(overrides))
    finally:
        if was:
            gh.clear()
            gh.initialize(saved)  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------ helpers
def _hash(obj) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _atomic_json(path: Path, obj) -> None:
    atomic_json(path, obj)


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def shard(items: Sequence, rank: int, world: int) -> list:
    """Round-robin shard ``rank`` of ``world`` (every item in exactly one shard, balanced)."""
    if world < 1 or not 0 <= rank < world:
        raise ValueError(f"bad shard {rank}/{world}")
    return list(items[rank::world])


class _Lock:
    """``WORK/.lock`` with the owner's pid: a second run on the same folder stops with a one-line error;
    the lock of a run that died (its pid is gone) is taken over.  While held, the release is registered
    with :mod:`murre.signals`, so even a stop that cannot unwind (a long native call) removes it."""

    def __init__(self, work: Path):
        self.path = work / ".lock"
        self._unregister = None

    def acquire(self) -> None:
        from murre import signals

        me = {"pid": os.getpid(), "host": socket.gethostname()}
        if self.path.exists():
            other = _read_json(self.path) or {}
            pid = other.get("pid")
            if other.get("host") == me["host"] and isinstance(pid, int) and pid != os.getpid() and _alive(pid):
                raise SceneError(f"{self.path}: another reconstruction (pid {pid}) is running on this folder")
        _atomic_json(self.path, me)
        self._unregister = signals.on_terminate(self.release)

    def release(self) -> None:
        if self._unregister is not None:
            self._unregister()
            self._unregister = None
        other = _read_json(self.path) or {}
        if other.get("pid") == os.getpid() and self.path.exists():
            try:
                self.path.unlink()
            except OSError:
                pass


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _cleanup_leftovers(work: Path) -> int:
    """Remove temporary files/folders (``.tmp_*``) a dead run left in the work folder (SfM's own excepted)."""
    n = 0
    roots = [work, work / "depth", work / "report_files"]
    for root in roots:
        if not root.is_dir():
            continue
        it = root.rglob(".tmp_*") if root.name == "depth" else root.glob(".tmp_*")
        for p in list(it):
            try:
                shutil.rmtree(p) if p.is_dir() else p.unlink()
                n += 1
            except OSError:
                pass
    return n


@dataclass
class ReconstructionResult:
    scene_dir: Path
    work_dir: Path
    mesh_path: Path | None
    points_path: Path | None
    report_path: Path | None
    metrics: dict | None
    depth_source: str
    stages: dict
    summary: dict

    @property
    def is_baseline(self) -> bool:
        return self.depth_source == "baseline"


# ------------------------------------------------------------------------------------------ depth stage
def _depth_done(work: Path, name: str, fp: str) -> bool:
    from murre.predict import is_finished

    return is_finished(work, name, fp)


def _empty_output(note: str, shape: tuple[int, int]):
    from murre.align import Alignment
    from murre.baseline import DepthOutput
    from murre.conditioning import Normalization

    return DepthOutput(np.zeros(shape, np.float32), None, Normalization(0.0, 1.0), Alignment(method="none"),
                       {}, note=note)


def _run_depth_views(job: dict, names: Sequence[str], device: str | None = None, position: int = 0,
                     log: Callable[[str], None] = print) -> list[str]:
    """Depth for ``names`` (a shard); ``job`` holds plain values only (it crosses process boundaries)."""
    from tqdm.auto import tqdm

    from murre.predict import capped_size, write_depth_outputs
    from murre.sparse import load_view_points, sparse_path

    work, image_dir = Path(job["work_dir"]), Path(job["image_dir"])
    sizes = {n: tuple(s) for n, s in job["sizes"].items()}
    cap = int(job.get("max_resolution") or 0)
    out_sizes = {n: capped_size(w, h, cap) for n, (w, h) in sizes.items()}  # the depth maps' (w, h)
    settings = {"source": job["source"], "fingerprint": job["fingerprint"], "max_resolution": cap}
    min_points = int(job["min_points"])
    progress = job["progress"]
    notes = []
    if job.get("deterministic") and job["source"] == "murre":  # (the baseline is numpy: nothing to pin)
        _deterministic_torch(int((job.get("model") or {}).get("seed") or 0))

    def points_of(n):
        p = sparse_path(work, n)
        if not p.is_file():
            raise SceneError(f"{p}: sparse points of view {n!r} missing (rerun the SfM stage: force=[sfm])")
        return load_view_points(p)

    if job["source"] == "baseline":
        from murre.baseline import baseline_depth

        bopt = _build(BaselineOptions, job["baseline"], "depth.baseline")
        bopt.min_points = min_points
        for n in tqdm(names, desc=f"depth (baseline){f' [{position}]' if position else ''}", unit="view",
                      disable=not progress, position=position, leave=False):
            w, h = out_sizes[n]
            out = baseline_depth(points_of(n), w, h, bopt)
            s = {**settings, **asdict(bopt)}
            if out.note:
                s["note"] = out.note
                notes.append(f"warning: view {n!r}: {out.note}")
                log(notes[-1])
            write_depth_outputs(work, n, out, s)
        return notes

    # Murre
    from murre.predict import check_finite_outputs, pipeline_from_config, resize_view, view_generator
    from murre.io.images import read_rgb, verify_image

    mcfg = dict(job["model"])
    if device is not None:
        mcfg["device"] = device
    vpb = int(mcfg.get("views_per_batch") or 4)
    seed = int(mcfg.get("seed") or 0)
    try:
        from murre.model.loading import CheckpointError
    except ImportError:  # pragma: no cover
        CheckpointError = ValueError  # type: ignore[misc,assignment]
    try:
        pipe, kwargs = pipeline_from_config(mcfg)
    except (CheckpointError, ValueError, OSError) as e:
        raise DepthStageError(f"{mcfg.get('checkpoint')}: cannot load the Murre checkpoint "
                              f"({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    cond = job.get("conditioning") or {}
    if cond.get("knn_k") is not None:
        pipe.register_to_config(knn_k=int(cond["knn_k"]))
    if cond.get("use_distance") is not None:
        pipe.register_to_config(use_distance=bool(cond["use_distance"]))
    if cond.get("keep_near_outliers") is not None:
        pipe.register_to_config(keep_near_outliers=bool(cond["keep_near_outliers"]))
    settings.update({k: v for k, v in kwargs.items() if isinstance(v, (int, float, str, bool, type(None)))})
    settings.update(seed=seed, scheduler=type(pipe.scheduler).__name__, dtype=str(pipe.unet.dtype),
                    checkpoint=str(mcfg.get("checkpoint")))
    bar = tqdm(total=len(names), desc=f"depth (murre){f' [{position}]' if position else ''}", unit="view",
               disable=not progress, position=position, leave=False)
    for s in range(0, len(names), vpb):
        batch, images, points = [], [], []
        for n in names[s:s + vpb]:
            vp = points_of(n)
            w, h = sizes[n]
            w2, h2 = out_sizes[n]
            if len(vp) < min_points:
                note = f"only {len(vp)} SfM point(s) (< min_points={min_points}): no depth"
                notes.append(f"warning: view {n!r}: {note}")
                log(notes[-1])
                write_depth_outputs(work, n, _empty_output(note, (h2, w2)), {**settings, "note": note})
                bar.update(1)
                continue
            try:
                verify_image(image_dir / n)
                img = read_rgb(image_dir / n)
            except ValueError as e:
                raise SceneError(str(e)) from None
            if img.shape[:2] != (h, w):
                raise SceneError(f"{image_dir / n}: image is {img.shape[1]}x{img.shape[0]} but its SfM camera is "
                                 f"{w}x{h}")
            if (w2, h2) != (w, h):
                img, vp = resize_view(img, vp, w2, h2)
            batch.append(n)
            images.append(img)
            points.append(vp)
        if batch:
            outs = pipe.predict_views(images, points, generator=[view_generator(seed, n) for n in batch],
                                      show_progress_bar=False, **kwargs)
            check_finite_outputs(outs, batch, str(mcfg.get("checkpoint")))
            for n, out in zip(batch, outs):
                write_depth_outputs(work, n, out, settings)
            bar.update(len(batch))
    bar.close()
    return notes


def _deterministic_torch(seed: int) -> None:
    """What ``deterministic=true`` pins in a depth process: torch's deterministic algorithms (an error
    rather than a nondeterministic kernel), cuDNN's, cuBLAS's workspace, and the global seeds (the
    per-view noise is already seeded from the view's name)."""
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    import torch

    torch.manual_seed(seed)
    np.random.seed(seed % 2 ** 32)
    torch.use_deterministic_algorithms(True, warn_only=False)
    if hasattr(torch.backends, "cudnn"):
        torch.backends.cudnn.deterministic = True
        torch.backends.cudnn.benchmark = False


def _run_share(group, job: dict, names: list, log, device: str | None = None) -> list[str]:
    """One rank's share of ``names`` (accelerate's split), then the meeting point every rank reaches when all
    views are written (an error of any rank stops every rank there).  The same code for launched ranks and
    the spawned local fallback."""
    mine = group.split(names)
    log(f"[depth] rank {group.rank}/{group.world}: {len(mine)} view(s)")
    dev = device if device is not None else (group.device if job["source"] == "murre" and
                                             str(job["model"].get("device") or "auto") in ("auto", "cuda") else None)
    notes = _run_depth_views(job, mine, device=dev, position=group.rank, log=log) if mine else []
    group.barrier("all views written")
    return notes


def _spawned_share(group, job: dict, names: list, devices: list) -> list[str]:
    return _run_share(group, job, names, lambda s: None, device=devices[group.rank])


def _depth_follower(scene: Path, opts: RunOptions, group, log) -> None:
    """A rank other than 0 of a launched run: wait for rank 0's SfM and depth job (or its error), write this
    rank's views, meet the others when all are written, done (rank 0 fuses, evaluates and reports)."""
    with group.guard():
        doc = group.broadcast("depth job")  # rank 0 finished SfM (or failed: GroupError naming it)
        try:
            _run_share(group, doc["job"], doc["names"], lambda s: log(f"[rank {group.rank}] {s}"))
        except OSError as e:  # disk full, read-only, permissions: one line naming the path (as on rank 0)
            if e.errno in OUTPUT_ERRNOS and not isinstance(e, FileNotFoundError):
                raise OutputError(os_error_message(e)) from None
            raise


def _worker_devices(job: dict, world: int) -> list[str | None]:
    if job["source"] != "murre":
        return [None] * world
    want = str(job["model"].get("device") or "auto")
    try:
        import torch

        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
    except Exception:  # pragma: no cover
        n = 0
    if want in ("auto", "cuda") and n >= 1:
        return [f"cuda:{r % n}" for r in range(world)]
    return [None] * world


def _run_sharded(job: dict, names: list, world: int, log) -> list[str]:
    """The local fallback without a launcher (``depth.num_processes=N``): N spawned processes form a gloo
    group and run :func:`_run_share`, the code of launched ranks."""
    from murre.distributed import spawn_group

    devices = _worker_devices(job, world)
    log(f"[depth] {len(names)} views split across {world} spawned processes"
        + (f" on {', '.join(d for d in devices if d)}" if any(devices) else ""))
    try:
        results = spawn_group(world, _spawned_share, job, names, devices, timeout_s=job.get("barrier_timeout_s", 6 * 3600.0))
    except RuntimeError as e:
        raise DepthStageError(str(e)) from None
    notes = [n for r in results for n in r]
    for n in notes:
        log(n)
    return notes


# ------------------------------------------------------------------------------------------ the run
class _Run:
    def __init__(self, scene_dir: Path, opts: RunOptions, log: Callable[[str], None]):
        self.scene_dir = scene_dir
        self.opts = opts
        self.work = Path(opts.work_dir) if opts.work_dir else scene_dir / "murre"
        self._log = log
        self.state_path = self.work / "run.json"
        prev = _read_json(self.state_path) or {}
        self.prev_stages = prev.get("stages", {}) if prev.get("version") == STATE_VERSION else {}
        self.stages: dict[str, dict] = {}
        self.invalid = False
        self.log_file = None
        self.group = None  # murre.distributed.ViewGroup of a launched run (rank 0 here)
        self.readonly = False  # the work folder cannot be written: only finished stages can be reused

    def log(self, msg: str) -> None:
        self._log(msg)
        if self.log_file is not None:
            try:
                self.log_file.write(msg + "\n")
                self.log_file.flush()
            except OSError as e:
                f, self.log_file = self.log_file, None
                raise OutputError(os_error_message(e, Path(f.name))) from None

    def _rel(self, path: Path) -> str:
        try:
            return Path(path).relative_to(self.work).as_posix()
        except ValueError:
            return str(path)

    def fresh(self, stage: str, fp: str, *outputs: Path) -> bool:
        """Whether ``stage`` can be reused: same fingerprint, finished, and every output still the file the
        stage recorded (size, then hash when the mtime moved): a replaced, truncated or emptied output,
        or one another run left half-way, makes the stage run again."""
        p = self.prev_stages.get(stage, {})
        ok = stage not in self.opts.force and p.get("fingerprint") == fp and bool(p.get("finished"))
        if ok:
            recs = p.get("outputs") or {}
            for o in outputs:
                if not record_matches(o, recs.get(self._rel(o))):
                    self.log(f"[{stage}] {o} is not the file this stage wrote "
                             f"({'missing' if not Path(o).exists() else 'replaced, truncated or emptied since'}): "
                             f"running the stage again")
                    ok = False
                    break
        if not ok:
            self.require_writable(stage)
        return ok

    def require_writable(self, stage: str) -> None:
        if self.readonly:
            raise OutputError(f"{self.work}: the work folder is read-only but the {stage} stage has to run "
                              f"(not finished, options or inputs changed); use a writable work_dir=PATH")

    def done(self, stage: str, fp: str, seconds: float, cached: bool, outputs: Sequence[Path] = (), **extra) -> None:
        prev = self.prev_stages.get(stage, {})
        rec = {"fingerprint": fp, "seconds": prev.get("seconds", seconds) if cached else seconds, "cached": cached,
               "finished": True, **({k: v for k, v in prev.items() if k not in ("fingerprint", "seconds", "cached",
                                                                                  "finished")} if cached else {}),
               **extra}
        if not cached:
            rec["outputs"] = {self._rel(o): file_record(o) for o in outputs if Path(o).is_file()}
        if cached:
            rec["wall_seconds"] = seconds
        self.stages[stage] = rec
        self.save()

    def save(self, **extra) -> None:
        import murre

        if self.readonly:
            return

        versions = {"murre": murre.__version__, "python": sys.version.split()[0]}
        for mod in ("numpy", "open3d", "pycolmap", "torch"):
            m = sys.modules.get(mod)
            if m is not None:
                versions[mod] = getattr(m, "__version__", "?")
        stages = {**self.prev_stages, **self.stages}
        doc = {"version": STATE_VERSION, "scene": str(self.scene_dir), "work_dir": str(self.work),
               "config": {**asdict(self.opts)}, "versions": versions, "stages": stages, **extra}
        _atomic_json(self.state_path, doc)
        self.prev_stages = stages


def _resolve_source(opts: RunOptions) -> str:
    ckpt = opts.model.get("checkpoint")
    src = opts.depth.source
    if src == "auto":
        return "murre" if ckpt else "baseline"
    if src == "murre" and not ckpt:
        raise ConfigError("depth.source=murre needs model.checkpoint=PATH (a local Murre checkpoint folder)")
    return src


BASELINE_NOTE = ("BASELINE DEPTH: no model.checkpoint given, so this is the KNN-densified SfM depth "
                 "(no learned model). Pass model.checkpoint=PATH to run Murre.")


def reconstruct(scene_dir: Path | str | None = None, cfg=None, *, overrides: Sequence[str] = (),
                log: Callable[[str], None] = print) -> ReconstructionResult:
    """Reconstruct ``scene_dir`` (or ``cfg.scene``) with config ``cfg`` (DictConfig / mapping /
    :class:`RunOptions`; default: ``configs/reconstruct.yaml`` composed with ``overrides``).

    Raises :class:`murre.scene.SceneError` (one-line message naming the file) on bad input.
    """
    if cfg is None:
        cfg = load_config(overrides)
    elif overrides:
        raise ValueError("pass either cfg or overrides, not both")
    opts = options_from_config(cfg)
    if scene_dir is not None:
        opts.scene = str(scene_dir)
    if not opts.scene:
        raise ConfigError("no scene folder given (scene=PATH)")
    scene = Path(opts.scene)
    if not scene.is_dir():
        raise SceneError(f"{scene}: scene folder does not exist")
    from murre.distributed import view_group

    # launched: the ranks meet twice (rank 0's depth job after SfM, all views written); an error on any rank
    # reaches the others there (murre.distributed.ViewGroup.guard)
    group = view_group(opts.depth.barrier_timeout_s, steps=2)
    if group is not None and not group.is_main:
        return _depth_follower(scene, opts, group, log)  # type: ignore[return-value]
    if group is not None:
        with group.guard():
            return _reconstruct_main(scene, opts, group, log)
    return _reconstruct_main(scene, opts, None, log)


def _reconstruct_main(scene: Path, opts: RunOptions, group, log) -> ReconstructionResult:
    """Rank 0 of a launched run, or the only process: lock, log, every stage."""
    run = _Run(scene, opts, log)
    run.group = group
    try:
        if run.work.is_dir() and not is_writable_dir(run.work):
            run.readonly = True  # a finished run still gives its summary
            run.log(f"[reconstruct] {run.work} is read-only: finished stages are reused and nothing is written "
                    f"(no lock, log or run.json)")
            return _reconstruct(run)
        ensure_dir(run.work)
        lock = _Lock(run.work)
        lock.acquire()
        try:
            try:
                run.log_file = open(run.work / "reconstruct.log", "a", encoding="utf-8")
            except OSError as e:
                raise OutputError(os_error_message(e, run.work / "reconstruct.log")) from None
            run.log(f"==== murre reconstruct {time.strftime('%Y-%m-%d %H:%M:%S')}: {scene} -> {run.work}")
            n = _cleanup_leftovers(run.work)
            if n:
                run.log(f"[reconstruct] removed {n} temporary file(s) left by an interrupted run")
            return _reconstruct(run)
        finally:
            if run.log_file is not None:
                try:
                    run.log_file.close()
                except OSError:
                    pass
            lock.release()
    except OSError as e:  # disk full, read-only, permissions: one line naming the path and the cause
        if e.errno in OUTPUT_ERRNOS and not isinstance(e, FileNotFoundError):
            raise OutputError(os_error_message(e)) from None
        raise


def _reconstruct(run: _Run) -> ReconstructionResult:
    from murre.evaluation.scene import evaluate_reconstruction, find_ground_truth, similarity_to_gt, write_metrics
    from murre.predict import depth_files
    from murre.scene import load_scene, views_from_reconstruction
    from murre.sfm import run_sfm

    from murre.predict import capped_size, check_checkpoint, checkpoint_identity

    opts, work, log = run.opts, run.work, run.log
    source = _resolve_source(opts)
    if source == "baseline":
        bar = "=" * 100
        log(bar)
        log("WARNING: " + BASELINE_NOTE)
        log(bar)
    else:  # before any stage: a missing or broken checkpoint must not surface after minutes of SfM
        check_checkpoint(opts.model["checkpoint"])
    if opts.deterministic:
        if opts.sfm.num_threads != 1:
            log(f"[reconstruct] deterministic=true: sfm.num_threads={opts.sfm.num_threads} -> 1 and deterministic "
                f"torch algorithms")
        opts.sfm.num_threads = 1
    t_total = time.perf_counter()

    # 1-2. SfM + sparse depth
    t0 = time.perf_counter()
    scene = load_scene(run.scene_dir, work)
    if run.readonly and not (work / "sfm" / "summary.json").is_file():
        run.require_writable("sfm")
    sfm = run_sfm(scene, opts.sfm, work_dir=work, force="sfm" in opts.force, log=log)
    rec = sfm.reconstruction
    views = views_from_reconstruction(rec)
    if not views:
        raise SceneError(f"{run.scene_dir}: SfM registered no view")
    model_files = sorted((work / "sfm" / "model").glob("*"))
    sfm_fp = _hash([json.loads((work / "sfm" / "state.json").read_text()).get("stages"),
                    [(p.name, p.stat().st_mtime_ns, p.stat().st_size) for p in model_files]])
    sfm_cached = all(v.get("cached") for v in sfm.summary.get("stages", {}).values())
    run.done("sfm", sfm_fp, time.perf_counter() - t0, sfm_cached,
             registered=len(views), total=len(scene.image_names))
    unregistered = sorted(set(scene.image_names) - {v.name for v in views})
    if unregistered:
        log(f"warning: {len(unregistered)} image(s) not registered by SfM (no depth, not fused), e.g. {unregistered[0]!r}")

    # 3-4. depth (+ alignment)
    t0 = time.perf_counter()
    if source == "murre":
        mdl = {k: v for k, v in opts.model.items() if k not in ("views_per_batch", "device", "channels_last")}
        src_fp = {"model": mdl, "checkpoint": checkpoint_identity(str(opts.model["checkpoint"])),
                  "conditioning": asdict(opts.conditioning)}
    else:
        b = asdict(opts.depth.baseline)
        if opts.conditioning.knn_k is not None:
            b["knn_k"] = int(opts.conditioning.knn_k)
        if opts.conditioning.keep_near_outliers is not None:
            b["keep_near_outliers"] = bool(opts.conditioning.keep_near_outliers)
        src_fp = {"baseline": b}
    cap = int(opts.depth.max_resolution)
    capped = [v for v in views if cap and max(v.width, v.height) > cap]
    # the cap changes the depth of the views it shrinks only: their sizes are in the fingerprint
    depth_fp = _hash([sfm_fp, source, opts.depth.min_points, src_fp]
                     + ([{v.name: capped_size(v.width, v.height, cap) for v in capped}] if capped else []))
    todo = [v for v in views if "depth" in opts.force or not _depth_done(work, v.name, depth_fp)]
    job = {
        "work_dir": str(work), "image_dir": str(sfm.image_dir), "source": source, "fingerprint": depth_fp,
        "min_points": opts.depth.min_points, "progress": bool(opts.progress),
        "sizes": {v.name: [v.width, v.height] for v in views}, "max_resolution": cap,
        "baseline": src_fp.get("baseline", asdict(opts.depth.baseline)), "model": dict(opts.model),
        "conditioning": asdict(opts.conditioning), "deterministic": bool(opts.deterministic),
        "barrier_timeout_s": float(opts.depth.barrier_timeout_s),
    }
    names = [v.name for v in todo]
    if capped:
        big = max(capped, key=lambda v: v.width * v.height)
        log(f"[depth] {len(capped)} view(s) larger than depth.max_resolution={cap} px are computed downscaled, e.g. "
            f"{big.name!r} {big.width}x{big.height} -> {'x'.join(map(str, capped_size(big.width, big.height, cap)))} "
            f"(depth.max_resolution=0 keeps the full size)")
    if names:
        run.require_writable("depth")
        need = sum(13 * np.prod(capped_size(v.width, v.height, cap)) for v in todo)  # npy + uncertainty + PNGs
        check_free_space(work / "depth", int(need), f"the depth maps of {len(todo)} view(s)")
        log(f"[depth] {source}: {len(names)} view(s) to compute, {len(views) - len(names)} finished")
    if run.group is not None:  # launched (accelerate launch / torchrun): every rank takes its share
        run.group.broadcast("depth job", {"job": job, "names": names})  # the other ranks wait for it
        log(f"[depth] {len(names)} view(s) split across {run.group.world} processes (accelerate)")
        _run_share(run.group, job, names, log)
    elif names:
        world = min(opts.depth.num_processes, len(names))
        if world > 1:
            _run_sharded(job, names, world, log)
        else:
            _run_depth_views(job, names, log=log)
    missing = [v.name for v in views if not _depth_done(work, v.name, depth_fp)]
    if missing:
        raise DepthStageError(f"{depth_files(work, missing[0]).meta}: depth of {len(missing)} view(s) not written")
    metas = [_read_json(depth_files(work, v.name).meta) or {} for v in views]
    empty = [m.get("name") for m in metas if m.get("settings", {}).get("note")]
    al = [m.get("alignment") or {} for m in metas if not m.get("settings", {}).get("note")]
    inl = [a.get("num_inliers", 0) / a["num_points"] for a in al if a.get("num_points")]
    fallbacks = sum(1 for a in al if a.get("fallback"))
    run.done("depth", depth_fp, time.perf_counter() - t0, not todo, source=source, views=len(views),
             computed=len(todo), empty_views=empty,
             alignment={"method": al[0].get("method") if al else None,
                        "mean_inlier_fraction": float(np.mean(inl)) if inl else None, "fallbacks": fallbacks})

    # 5. fusion
    t0 = time.perf_counter()
    depth_stats = [(v.name, depth_files(work, v.name).depth.stat().st_mtime_ns, depth_files(work, v.name).depth.stat().st_size)
                   for v in views]
    fus_fp = _hash([depth_fp, depth_stats, asdict(opts.fusion)])
    mesh_path, points_path = work / "mesh.ply", work / "points.ply"
    want = [p for p, on in ((mesh_path, opts.fusion.method in ("both", "tsdf")),
                            (points_path, opts.fusion.method in ("both", "points"))) if on]
    fusion_stats = run.prev_stages.get("fusion", {}).get("stats", {})
    if run.fresh("fusion", fus_fp, *want):
        run.done("fusion", fus_fp, time.perf_counter() - t0, True)
    else:
        fusion_stats = fuse_work_dir(work, opts.fusion, log, bool(opts.progress))
        for p in (mesh_path, points_path):
            if p not in want and p.exists():
                p.unlink()
        run.done("fusion", fus_fp, time.perf_counter() - t0, False, outputs=want, stats=fusion_stats)

    # 6. evaluation
    t0 = time.perf_counter()
    gt = find_ground_truth(run.scene_dir, opts.evaluation)
    metrics = None

    def where(p):  # relative to the scene when inside it: a moved scene folder keeps its cache
        try:
            return Path(p).resolve().relative_to(run.scene_dir.resolve()).as_posix()
        except ValueError:
            return str(p)

    gt_stats = [(where(p), p.stat().st_mtime_ns) for p in (gt.mesh, gt.cameras) if p is not None]
    eval_fp = _hash([fus_fp, asdict(opts.evaluation), gt_stats, where(gt.depth_dir) if gt.depth_dir else None])
    metrics_path = work / "metrics.json"
    if not (opts.evaluation.enabled and gt.any):
        if metrics_path.exists() and not run.readonly:
            metrics_path.unlink()
        run.done("evaluation", eval_fp, time.perf_counter() - t0, False, skipped="no ground truth" if not gt.any else "disabled")
    elif run.fresh("evaluation", eval_fp, metrics_path):
        metrics = _read_json(metrics_path)
        run.done("evaluation", eval_fp, time.perf_counter() - t0, True)
    else:
        log("[evaluation] comparing with the scene's ground truth")
        metrics = evaluate_reconstruction(run.scene_dir, work, opts.evaluation,
                                          mesh_path if mesh_path in want else None,
                                          points_path if points_path in want else None, log=log)
        if metrics is not None:
            write_metrics(metrics_path, metrics)
        run.done("evaluation", eval_fp, time.perf_counter() - t0, False, outputs=[metrics_path])

    # 7. report
    report_path = work / "report.html" if opts.report.enabled else None
    t0 = time.perf_counter()
    if opts.report.enabled:
        rep_fp = _hash([eval_fp, asdict(opts.report), {k: v.get("fingerprint") for k, v in run.stages.items()}])
        if run.fresh("report", rep_fp, report_path):
            run.done("report", rep_fp, time.perf_counter() - t0, True)
        else:
            from murre.report import write_report

            stage_times = {k: v for k, v in run.stages.items()}
            sim = similarity_to_gt(views, str(sfm.summary.get("mode", "")).startswith("triangulation"), gt) if gt.any else None
            write_report(report_path, work_dir=work, scene_dir=run.scene_dir,
                         title=f"murre reconstruction: {run.scene_dir.name}",
                         source_note=BASELINE_NOTE if source == "baseline" else
                         f"Depth: Murre ({opts.model.get('checkpoint')})", is_baseline=source == "baseline",
                         sfm_summary=sfm.summary, stages=stage_times, metrics=metrics,
                         fusion_stats=fusion_stats, views=views, gt=gt if gt.any else None,
                         gt_scale=sim.scale if sim is not None else None,
                         gt_depth_scale=opts.evaluation.gt_depth_scale, options=opts.report, log=log,
                         progress=bool(opts.progress))
            run.done("report", rep_fp, time.perf_counter() - t0, False, outputs=[report_path])

    summary = {"scene": str(run.scene_dir), "work_dir": str(work), "depth_source": source,
               "registered": len(views), "images": len(scene.image_names), "unregistered": unregistered,
               "empty_views": empty, "sfm": sfm.summary.get("reconstruction", {}), "sfm_mode": sfm.summary.get("mode"),
               "fusion": fusion_stats, "total_seconds": time.perf_counter() - t_total}
    run.save(summary=summary)
    result = ReconstructionResult(run.scene_dir, work, mesh_path if mesh_path.exists() else None,
                                  points_path if points_path.exists() else None, report_path, metrics, source,
                                  dict(run.stages), summary)
    for line in format_run_summary(result).splitlines():
        log(line)
    return result


def fuse_work_dir(work_dir: Path | str, options: FusionOptions | None = None, log: Callable[[str], None] = print,
                  progress: bool = True) -> dict:
    """Fuse the depth maps of a work folder into ``mesh.ply`` / ``points.ply`` there; returns the stats.

    The views are the SfM model's registered views with a finished depth map, in the SfM frame.  Depth
    maps larger than ``options.max_resolution`` are read downscaled; the fused points are voxel-downsampled
    to the TSDF voxel unless ``points.keep_all``."""
    from murre.fusion.points import fuse_points, neighbors_by_distance, neighbors_from_point_ids
    from murre.fusion.tsdf import fuse_tsdf, resolve_geometry
    from murre.fusion.views import fusion_views, scene_bounds, sfm_points
    from murre.sparse import load_view_points, sparse_path

    work = Path(work_dir)
    fo = options or FusionOptions()
    try:
        fo.validate()
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError(str(e)) from None
    fviews = fusion_views(work, log=log, max_resolution=fo.max_resolution)
    big = [v for v in fviews if v.capped_size() is not None]
    if big:
        v = big[0]
        log(f"[fusion] {len(big)} depth map(s) larger than fusion.max_resolution={fo.max_resolution} px are read "
            f"downscaled, e.g. {v.name!r} {v.depth_size[0]}x{v.depth_size[1]} -> "
            f"{'x'.join(map(str, v.capped_size()))} (fusion.max_resolution=0 keeps the full size)")
    bounds = scene_bounds(sfm_points(work))
    stats = {}
    if fo.method in ("both", "tsdf"):
        mesh = fuse_tsdf(fviews, bounds, fo.tsdf, log=log, progress=progress)
        mesh.write(work / "mesh.ply")
        stats["tsdf"] = mesh.stats
    if fo.method in ("both", "points"):
        k = fo.points.num_neighbors
        nb = neighbors_by_distance(fviews, k)
        if fo.neighbors == "shared_points":
            ids = {}
            for v in fviews:
                p = sparse_path(work, v.name)
                vp = load_view_points(p) if p.is_file() else None
                ids[v.name] = vp.point3D_id if vp is not None and vp.point3D_id is not None else np.zeros(0, np.int64)
            shared = neighbors_from_point_ids(ids, k)
            nb = {n: (shared.get(n) or nb[n]) for n in nb}
        voxel = None
        if not fo.points.keep_all:
            voxel = fo.points.voxel_size or resolve_geometry(fviews, bounds, fo.tsdf).voxel_size
        res = fuse_points(fviews, work / "points.ply", fo.points, neighbors=nb, scene_diagonal=bounds.diagonal,
                          log=log, progress=progress, voxel_size=voxel)
        stats["points"] = res.stats
    return stats


def format_run_summary(r: ReconstructionResult) -> str:
    """The one-screen summary printed at the end of a run."""
    s = r.summary
    L = ["", "=" * 78, f"murre reconstruct: {s['scene']}", "-" * 78]
    if r.is_baseline:
        L.append("DEPTH SOURCE: BASELINE (KNN-densified SfM depth, no model; set model.checkpoint=PATH for Murre)")
    else:
        L.append("depth source: Murre")
    sf = s.get("sfm", {})
    L.append(f"SfM ({s.get('sfm_mode')}): {s['registered']}/{s['images']} images registered, {sf.get('points', 0)} "
             f"points, mean track {sf.get('mean_track_length', 0):.2f}, reproj. error "
             f"{sf.get('mean_reprojection_error', 0):.3f} px")
    d = r.stages.get("depth", {})
    al = d.get("alignment") or {}
    line = f"depth: {s['registered']} views ({d.get('computed', 0)} computed now)"
    if s.get("empty_views"):
        line += f", {len(s['empty_views'])} without depth (too few SfM points)"
    if al.get("mean_inlier_fraction") is not None and al.get("method") not in (None, "none"):
        line += f"; alignment {al['method']}: {100 * al['mean_inlier_fraction']:.0f} % inliers, {al['fallbacks']} fallbacks"
    L.append(line)
    fs = s.get("fusion") or {}
    if "tsdf" in fs:
        t = fs["tsdf"]
        L.append(f"mesh: {t['vertices']} vertices, {t['triangles']} triangles (voxel {t['voxel_size']:.4g}, "
                 f"{t['chunks']} chunk(s), {t['floater_vertices_removed']} floater vertices removed)")
    if "points" in fs:
        L.append(f"points: {fs['points']['points']} ({100 * fs['points']['kept_fraction']:.1f} % of pixels consistent)")
    m = r.metrics
    if m:
        if "depth" in m:
            dm = m["depth"]["mean"]
            L.append(f"depth vs GT: AbsRel {dm['abs_rel']:.4f}  RMSE {dm['rmse']:.4g}  delta1 {dm['delta1']:.4f}"
                     + ("  (median-scaled)" if m["depth"].get("median_scaled") else ""))
        for kind in ("mesh", "points"):
            for thr, mm in (m.get(kind) or {}).items():
                L.append(f"{kind} vs GT @ {thr}: acc {mm['accuracy']:.4g}  comp {mm['completeness']:.4g}  "
                         f"P {mm['precision']:.3f}  R {mm['recall']:.3f}  F {mm['fscore']:.3f}")
    else:
        L.append("evaluation: no ground truth in the scene")
    L.append("time: " + " | ".join(f"{k} {v.get('seconds', 0):.1f}s{' (cached)' if v.get('cached') else ''}"
                                   for k, v in r.stages.items()) + f" | total {s['total_seconds']:.1f}s")
    outs = [str(p) for p in (r.mesh_path, r.points_path, r.report_path) if p is not None]
    L.append("outputs: " + ", ".join(outs))
    L.append("=" * 78)
    return "\n".join(L)
