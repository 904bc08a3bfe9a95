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
the summary and the report say so.  ``depth.num_processes > 1`` shards the views across that many
spawned processes (one GPU each when there are enough GPUs).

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
import tempfile
import time
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from murre.baseline import BaselineOptions
from murre.fusion.evaluate import EvaluationOptions
from murre.fusion.points import PointFusionOptions
from murre.fusion.tsdf import TsdfOptions
from murre.report import ReportOptions
from murre.scene import SceneError
from murre.sfm import SfmOptions

__all__ = ["reconstruct", "load_config", "options_from_config", "RunOptions", "DepthOptions", "FusionOptions",
           "ConditioningOptions", "ReconstructionResult", "ConfigError", "format_run_summary", "STAGES",
           "shard", "CONFIG_DIR", "fuse_work_dir", "BASELINE_NOTE"]

STAGES = ("sfm", "depth", "fusion", "evaluation", "report")
DEPTH_SOURCES = ("auto", "murre", "baseline")
FUSION_METHODS = ("both", "tsdf", "points")
CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
STATE_VERSION = 1


class ConfigError(SceneError):
    """A configuration value or key is wrong (one line)."""


class DepthStageError(SceneError):
    """The depth stage failed (one line)."""


# ------------------------------------------------------------------------------------------ options
@dataclass
class DepthOptions:
    source: str = "auto"  # auto (murre when model.checkpoint is set, else baseline) | murre | baseline
    num_processes: int = 1  # >1: views sharded across spawned processes (one GPU each when available)
    min_points: int = 10  # views with fewer SfM points get no depth (both sources)
    baseline: BaselineOptions = field(default_factory=BaselineOptions)

    def validate(self) -> None:
        if self.source not in DEPTH_SOURCES:
            raise ConfigError(f"depth.source must be one of {DEPTH_SOURCES}, got {self.source!r}")
        if self.num_processes < 1:
            raise ConfigError(f"depth.num_processes must be >= 1, got {self.num_processes}")
        self.baseline.validate()


@dataclass
class FusionOptions:
    method: str = "both"  # both | tsdf (mesh.ply) | points (points.ply)
    neighbors: str = "shared_points"  # point fusion neighbours: shared_points (SfM covisibility) | distance
    tsdf: TsdfOptions = field(default_factory=TsdfOptions)
    points: PointFusionOptions = field(default_factory=PointFusionOptions)

    def validate(self) -> None:
        if self.method not in FUSION_METHODS:
            raise ConfigError(f"fusion.method must be one of {FUSION_METHODS}, got {self.method!r}")
        if self.neighbors not in ("shared_points", "distance"):
            raise ConfigError(f"fusion.neighbors must be shared_points or distance, got {self.neighbors!r}")
        self.tsdf.validate()
        self.points.validate()


@dataclass
class ConditioningOptions:
    knn_k: int | None = None  # overrides the checkpoint's knn_k (murre) and baseline.k
    distance_map: bool | None = None  # overrides the checkpoint's use_distance (murre)
    keep_near_outliers: bool | None = None  # overrides the checkpoint's keep_near_outliers and the baseline's


@dataclass
class RunOptions:
    scene: str | None = None
    work_dir: str | None = None
    force: list = field(default_factory=list)
    progress: bool = True
    sfm: SfmOptions = field(default_factory=SfmOptions)
    depth: DepthOptions = field(default_factory=DepthOptions)
    fusion: FusionOptions = field(default_factory=FusionOptions)
    evaluation: EvaluationOptions = field(default_factory=EvaluationOptions)
    report: ReportOptions = field(default_factory=ReportOptions)
    conditioning: ConditioningOptions = field(default_factory=ConditioningOptions)
    model: dict = field(default_factory=dict)


def _build(cls, data: Mapping | None, where: str):
    """Instantiate dataclass ``cls`` from a mapping, recursively; unknown keys raise ConfigError."""
    data = dict(data or {})
    names = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(f"unknown config key(s) {', '.join(f'{where}.{k}' if where else k for k in unknown)} "
                          f"(known: {', '.join(names)})")
    kwargs = {}
    defaults = cls()
    for k, v in data.items():
        cur = getattr(defaults, k)
        if is_dataclass(cur):
            kwargs[k] = _build(type(cur), v, f"{where}.{k}" if where else k)
        else:
            kwargs[k] = list(v) if isinstance(v, tuple) else v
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
        opts.sfm.validate()
    except ValueError as e:
        raise ConfigError(str(e)) from None
    try:
        opts.depth.validate()
        opts.fusion.validate()
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError(str(e)) from None
    _check_model_keys(opts.model)
    return opts


def _check_model_keys(model: dict) -> None:
    try:
        from murre.predict import _RUNTIME_KEYS, PREDICT_KEYS
    except ImportError:  # pragma: no cover - older predict module
        return
    unknown = sorted(set(model) - set(PREDICT_KEYS) - set(_RUNTIME_KEYS))
    if unknown:
        raise ConfigError(f"unknown config key(s) {', '.join('model.' + k for k in unknown)}")


def load_config(overrides: Sequence[str] = (), config_dir: Path | str | None = None, config_name: str = "reconstruct"):
    """Compose ``configs/reconstruct.yaml`` with Hydra overrides (``["fusion=coarse", "depth.num_processes=2"]``)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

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
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp_", suffix=".json", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(obj, f, indent=1, sort_keys=True, default=str)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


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
    the lock of a run that died (its pid is gone) is taken over."""

    def __init__(self, work: Path):
        self.path = work / ".lock"

    def acquire(self) -> None:
        me = {"pid": os.getpid(), "host": socket.gethostname()}
        if self.path.exists():
            other = _read_json(self.path) or {}
            pid = other.get("pid")
            if other.get("host") == me["host"] and isinstance(pid, int) and pid != os.getpid() and _alive(pid):
                raise SceneError(f"{self.path}: another reconstruction (pid {pid}) is running on this folder")
        _atomic_json(self.path, me)

    def release(self) -> None:
        other = _read_json(self.path) or {}
        if other.get("pid") == os.getpid() and self.path.exists():
            self.path.unlink()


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
def _checkpoint_identity(path: str) -> dict:
    p = Path(path).expanduser()
    if not p.is_dir():
        raise ConfigError(f"{p}: model.checkpoint is not a folder")
    files = {}
    for q in sorted(p.rglob("*")):
        if q.is_file() and q.suffix in (".json", ".safetensors", ".bin", ".pt", ".txt"):
            st = q.stat()
            files[q.relative_to(p).as_posix()] = [st.st_size, st.st_mtime_ns]
    return {"path": str(p.resolve()), "files": _hash(files)}


def _depth_done(work: Path, name: str, fp: str) -> bool:
    from murre.predict import depth_files

    f = depth_files(work, name)
    if not (f.meta.is_file() and f.depth.is_file()):
        return False
    meta = _read_json(f.meta)
    if not meta or meta.get("settings", {}).get("fingerprint") != fp:
        return False
    return _npy_complete(f.depth) and (not meta.get("has_uncertainty") or _npy_complete(f.uncertainty))


def _npy_complete(path: Path) -> bool:
    """The .npy header is readable and the file holds exactly the array it announces (cheap: header only)."""
    try:
        with open(path, "rb") as fh:
            version = np.lib.format.read_magic(fh)
            reader = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, _, dtype = reader(fh)
            start = fh.tell()
        return path.stat().st_size == start + int(np.prod(shape)) * np.dtype(dtype).itemsize
    except (OSError, ValueError, EOFError):
        return False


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

    from murre.predict import write_depth_outputs
    from murre.sparse import load_view_points, sparse_path

    work, image_dir = Path(job["work_dir"]), Path(job["image_dir"])
    sizes = {n: tuple(s) for n, s in job["sizes"].items()}
    settings = {"source": job["source"], "fingerprint": job["fingerprint"]}
    min_points = int(job["min_points"])
    progress = job["progress"]
    notes = []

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
            w, h = sizes[n]
            out = baseline_depth(points_of(n), w, h, bopt)
            s = {**settings, **asdict(bopt)}
            if out.note:
                s["note"] = out.note
                notes.append(f"warning: view {n!r}: {out.note}")
                log(notes[-1])
            write_depth_outputs(work, n, out, s)
        return notes

    # Murre
    from murre.predict import pipeline_from_config, view_generator
    from murre.vis import read_rgb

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
    if cond.get("distance_map") is not None:
        pipe.register_to_config(use_distance=bool(cond["distance_map"]))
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
            if len(vp) < min_points:
                note = f"only {len(vp)} SfM point(s) (< min_points={min_points}): no depth"
                notes.append(f"warning: view {n!r}: {note}")
                log(notes[-1])
                write_depth_outputs(work, n, _empty_output(note, (h, w)), {**settings, "note": note})
                bar.update(1)
                continue
            try:
                img = read_rgb(image_dir / n)
            except ValueError as e:
                raise SceneError(str(e)) from None
            if img.shape[:2] != (h, w):
                raise SceneError(f"{image_dir / n}: image is {img.shape[1]}x{img.shape[0]} but its SfM camera is "
                                 f"{w}x{h}")
            batch.append(n)
            images.append(img)
            points.append(vp)
        if batch:
            outs = pipe.predict_views(images, points, generator=[view_generator(seed, n) for n in batch],
                                      show_progress_bar=False, **kwargs)
            for n, out in zip(batch, outs):
                write_depth_outputs(work, n, out, settings)
            bar.update(len(batch))
    bar.close()
    return notes


def _depth_worker(rank: int, world: int, job: dict, names: list, device: str | None, queue) -> None:
    """Entry point of a spawned depth process."""
    try:
        notes = _run_depth_views(job, names, device=device, position=rank, log=lambda s: None)
        queue.put((rank, "ok", notes))
    except SceneError as e:
        queue.put((rank, "error", str(e)))
        sys.exit(1)
    except BaseException as e:  # noqa: BLE001 - reported to the parent as one line
        queue.put((rank, "error", f"depth worker {rank}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"))
        sys.exit(1)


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
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    queue = ctx.SimpleQueue()
    devices = _worker_devices(job, world)
    procs = []
    for r in range(world):
        p = ctx.Process(target=_depth_worker, args=(r, world, job, shard(names, r, world), devices[r], queue),
                        name=f"murre-depth-{r}")
        p.start()
        procs.append(p)
    log(f"[depth] {len(names)} views sharded across {world} processes"
        + (f" on {', '.join(d for d in devices if d)}" if any(devices) else ""))
    for p in procs:
        p.join()
    results = {}
    while not queue.empty():
        r, status, payload = queue.get()
        results[r] = (status, payload)
    notes: list[str] = []
    for r, p in enumerate(procs):
        status, payload = results.get(r, ("error", f"depth worker {r} died (exit code {p.exitcode})"))
        if status != "ok":
            raise DepthStageError(payload)
        notes += payload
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

    def log(self, msg: str) -> None:
        self._log(msg)
        if self.log_file is not None:
            self.log_file.write(msg + "\n")
            self.log_file.flush()

    def fresh(self, stage: str, fp: str, *outputs: Path) -> bool:
        p = self.prev_stages.get(stage, {})
        ok = (stage not in self.opts.force and p.get("fingerprint") == fp and p.get("finished")
              and all(o.exists() for o in outputs))
        return bool(ok)

    def done(self, stage: str, fp: str, seconds: float, cached: bool, **extra) -> None:
        prev = self.prev_stages.get(stage, {})
        rec = {"fingerprint": fp, "seconds": prev.get("seconds", seconds) if cached else seconds, "cached": cached,
               "finished": True, **({k: v for k, v in prev.items() if k not in ("fingerprint", "seconds", "cached",
                                                                                  "finished")} if cached else {}),
               **extra}
        if cached:
            rec["wall_seconds"] = seconds
        self.stages[stage] = rec
        self.save()

    def save(self, **extra) -> None:
        import murre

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
    run = _Run(scene, opts, log)
    run.work.mkdir(parents=True, exist_ok=True)
    lock = _Lock(run.work)
    lock.acquire()
    try:
        run.log_file = open(run.work / "reconstruct.log", "a", encoding="utf-8")
        run.log(f"==== murre reconstruct {time.strftime('%Y-%m-%d %H:%M:%S')}: {scene} -> {run.work}")
        n = _cleanup_leftovers(run.work)
        if n:
            run.log(f"[reconstruct] removed {n} temporary file(s) left by an interrupted run")
        return _reconstruct(run)
    finally:
        if run.log_file is not None:
            run.log_file.close()
        lock.release()


def _reconstruct(run: _Run) -> ReconstructionResult:
    from murre.fusion.evaluate import evaluate_reconstruction, find_ground_truth, similarity_to_gt, write_metrics
    from murre.predict import depth_files
    from murre.scene import load_scene, views_from_reconstruction
    from murre.sfm import run_sfm

    opts, work, log = run.opts, run.work, run.log
    source = _resolve_source(opts)
    if source == "baseline":
        bar = "=" * 100
        log(bar)
        log("WARNING: " + BASELINE_NOTE)
        log(bar)
    t_total = time.perf_counter()

    # 1-2. SfM + sparse depth
    t0 = time.perf_counter()
    scene = load_scene(run.scene_dir, work)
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
        src_fp = {"model": mdl, "checkpoint": _checkpoint_identity(str(opts.model["checkpoint"])),
                  "conditioning": asdict(opts.conditioning)}
    else:
        b = asdict(opts.depth.baseline)
        if opts.conditioning.knn_k is not None:
            b["k"] = int(opts.conditioning.knn_k)
        if opts.conditioning.keep_near_outliers is not None:
            b["keep_near_outliers"] = bool(opts.conditioning.keep_near_outliers)
        src_fp = {"baseline": b}
    depth_fp = _hash([sfm_fp, source, opts.depth.min_points, src_fp])
    todo = [v for v in views if "depth" in opts.force or not _depth_done(work, v.name, depth_fp)]
    job = {
        "work_dir": str(work), "image_dir": str(sfm.image_dir), "source": source, "fingerprint": depth_fp,
        "min_points": opts.depth.min_points, "progress": bool(opts.progress),
        "sizes": {v.name: [v.width, v.height] for v in views},
        "baseline": src_fp.get("baseline", asdict(opts.depth.baseline)), "model": dict(opts.model),
        "conditioning": asdict(opts.conditioning),
    }
    if todo:
        names = [v.name for v in todo]
        log(f"[depth] {source}: {len(names)} view(s) to compute, {len(views) - len(names)} finished")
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
        run.done("fusion", fus_fp, time.perf_counter() - t0, False, stats=fusion_stats)

    # 6. evaluation
    t0 = time.perf_counter()
    gt = find_ground_truth(run.scene_dir, opts.evaluation)
    metrics = None
    gt_stats = [(str(p), p.stat().st_mtime_ns) for p in (gt.mesh, gt.cameras) if p is not None]
    eval_fp = _hash([fus_fp, asdict(opts.evaluation), gt_stats, str(gt.depth_dir)])
    metrics_path = work / "metrics.json"
    if not (opts.evaluation.enabled and gt.any):
        if metrics_path.exists():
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
        run.done("evaluation", eval_fp, time.perf_counter() - t0, False)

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
            run.done("report", rep_fp, time.perf_counter() - t0, False)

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

    The views are the SfM model's registered views with a finished depth map, in the SfM frame."""
    from murre.fusion.points import fuse_points, neighbors_by_distance, neighbors_from_point_ids
    from murre.fusion.tsdf import fuse_tsdf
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
    fviews = fusion_views(work, log=log)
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
        res = fuse_points(fviews, work / "points.ply", fo.points, neighbors=nb, scene_diagonal=bounds.diagonal,
                          log=log, progress=progress)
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
