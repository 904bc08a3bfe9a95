"""A scene's views through the one per-view loop (:func:`murre.depth.predict.predict_scene`), on one process,
on spawned local processes (a gloo group) or on launched ranks (``accelerate launch`` / ``torchrun``).

All of them run the same code, :func:`run_share`; the views of a shard go through :func:`run_views`.  The
*job* (:func:`depth_job`) crosses process boundaries, so it holds plain values only: ``work_dir``,
``image_dir``, ``source`` (``murre`` | ``baseline``), ``fingerprint``, ``min_points``, ``progress``, ``sizes``,
``max_resolution``, ``baseline`` (the BaselineOptions fields), ``model`` (the model group), ``conditioning``
(overrides), ``deterministic``, ``barrier_timeout_s``.  The caller (reconstruct's depth stage) decides which
views are still to compute and records the stage."""
from __future__ import annotations

import os
from dataclasses import asdict
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from murre.core.atomic import OUTPUT_ERRNOS, OutputError, os_error_message
from murre.core.errors import CheckpointError, ConfigError, SceneError, UsageError
from murre.core.schema import build_options
from murre.depth.baseline import BaselineOptions, BaselineSource
from murre.depth.conditioning import ConditioningConfig
from murre.depth.distributed import spawn_group
from murre.depth.options import DepthOptions, ModelOptions
from murre.depth.predict import pipeline_from_config, predict_scene
from murre.depth.sparse import sparse_path

__all__ = ["DepthStageError", "shard", "depth_job", "run_views", "run_share", "run_sharded", "follow_depth_job"]


class DepthStageError(UsageError):
    """The depth stage failed (one line)."""


def shard(items: Sequence, rank: int, world: int) -> list:
    """Round-robin shard ``rank`` of ``world`` (every item in exactly one shard, balanced)."""
    if world < 1 or not 0 <= rank < world:
        raise ValueError(f"bad shard {rank}/{world}")
    return list(items[rank::world])


def depth_job(work_dir: Path | str, image_dir: Path | str, views: Sequence, source: str, fingerprint: str,
              options: DepthOptions, model: ModelOptions, conditioning: ConditioningConfig, *, progress: bool = True,
              deterministic: bool = False) -> dict:
    """The job of a depth stage: its views' sizes (``views``: anything with ``name``, ``width``, ``height``),
    the source, the stage's ``fingerprint`` and its options, as plain values."""
    return {"work_dir": str(work_dir), "image_dir": str(image_dir), "source": source, "fingerprint": fingerprint,
            "min_points": int(options.min_points), "progress": bool(progress),
            "sizes": {v.name: [int(v.width), int(v.height)] for v in views},
            "max_resolution": int(options.max_resolution), "baseline": asdict(options.baseline),
            "model": asdict(model), "conditioning": asdict(conditioning), "deterministic": bool(deterministic),
            "barrier_timeout_s": float(options.barrier_timeout_s)}


def run_views(job: dict, names: Sequence[str], device: str | None = None, position: int = 0,
              log: Callable[[str], None] = print) -> list[str]:
    """Depth for ``names`` (a shard) through :func:`murre.depth.predict.predict_scene`, the one per-view loop;
    returns the warnings of views written without depth.  ``job`` holds plain values only (it crosses
    process boundaries)."""
    work, image_dir = Path(job["work_dir"]), Path(job["image_dir"])
    missing = [n for n in names if not sparse_path(work, n).is_file()]
    if missing:
        raise SceneError(f"{sparse_path(work, missing[0])}: sparse points of view {missing[0]!r} missing (rerun the "
                         f"SfM stage: force=[sfm])")
    min_points = int(job["min_points"])
    tag = f" [{position}]" if position else ""
    # the views are the stage's unfinished ones: predict_scene writes them all, under the stage's fingerprint
    common = dict(overwrite=True, progress=bool(job["progress"]), max_resolution=int(job.get("max_resolution") or 0),
                  log=log, fingerprint=job["fingerprint"], sizes={n: tuple(s) for n, s in job["sizes"].items()},
                  position=position, leave=False)
    if job["source"] == "baseline":  # (numpy: nothing to pin for deterministic=true)
        bopt = build_options(BaselineOptions, job["baseline"], "depth.baseline")
        bopt.min_points = min_points
        return predict_scene(BaselineSource(bopt, job.get("conditioning")), work, image_dir, names, views_per_batch=1,
                             desc=f"depth (baseline){tag}", **common).notes

    # Murre
    if job.get("deterministic"):
        _deterministic_torch(int(job["model"]["seed"]))
    mcfg = dict(job["model"])  # the model group, every key (murre.depth.options.ModelOptions)
    if device is not None:
        mcfg["device"] = device
    vpb, seed = int(mcfg["views_per_batch"]), int(mcfg["seed"])
    try:
        pipe, kwargs = pipeline_from_config(mcfg)
    except ConfigError:  # a setting the checkpoint cannot run (one line naming the key)
        raise
    except (CheckpointError, ValueError, OSError) as e:
        raise DepthStageError(f"{mcfg.get('checkpoint')}: cannot load the Murre checkpoint "
                              f"({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    # conditioning.* overrides: call arguments (the loaded config is kept); None: the checkpoint's
    conditioning = asdict(ConditioningConfig.from_mapping(job.get("conditioning")))
    return predict_scene(pipe, work, image_dir, names, views_per_batch=vpb, seed=seed,
                         checkpoint=str(mcfg.get("checkpoint")), min_points=min_points, conditioning=conditioning,
                         desc=f"depth (murre){tag}", **common, **kwargs).notes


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


def run_share(group, job: dict, names: list, log, device: str | None = None) -> list[str]:
    """One rank's share of ``names`` (accelerate's split), then the meeting point every rank reaches when all
    views are written (an error of any rank stops every rank there).  The same code for launched ranks and
    the spawned local fallback."""
    mine = group.split(names)
    log(f"[depth] rank {group.rank}/{group.world}: {len(mine)} view(s)")
    dev = device if device is not None else (group.device if job["source"] == "murre" and
                                             str(job["model"]["device"]) in ("auto", "cuda") else None)
    notes = run_views(job, mine, device=dev, position=group.rank, log=log) if mine else []
    group.barrier("all views written")
    return notes


def _spawned_share(group, job: dict, names: list, devices: list) -> list[str]:
    return run_share(group, job, names, lambda s: None, device=devices[group.rank])


def follow_depth_job(group, log) -> None:
    """A rank other than 0 of a launched run: wait for rank 0's SfM and depth job (or its error), write this
    rank's views, meet the others when all are written, done (rank 0 fuses, evaluates and reports)."""
    with group.guard():
        doc = group.broadcast("depth job")  # rank 0 finished SfM (or failed: GroupError naming it)
        try:
            run_share(group, doc["job"], doc["names"], lambda s: log(f"[rank {group.rank}] {s}"))
        except OSError as e:  # disk full, read-only, permissions: one line naming the path (as on rank 0)
            if e.errno in OUTPUT_ERRNOS and not isinstance(e, FileNotFoundError):
                raise OutputError(os_error_message(e)) from None
            raise


def _worker_devices(job: dict, world: int) -> list[str | None]:
    if job["source"] != "murre":
        return [None] * world
    want = str(job["model"]["device"])
    try:
        import torch

        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
    except Exception:  # pragma: no cover
        n = 0
    if want in ("auto", "cuda") and n >= 1:
        return [f"cuda:{r % n}" for r in range(world)]
    return [None] * world


def run_sharded(job: dict, names: list, world: int, log) -> list[str]:
    """The local fallback without a launcher (``depth.num_processes=N``): N spawned processes form a gloo
    group and run :func:`run_share`, the code of launched ranks."""
    devices = _worker_devices(job, world)
    log(f"[depth] {len(names)} views split across {world} spawned processes"
        + (f" on {', '.join(d for d in devices if d)}" if any(devices) else ""))
    try:
        results = spawn_group(world, _spawned_share, job, names, devices, timeout_s=job["barrier_timeout_s"])
    except RuntimeError as e:
        raise DepthStageError(str(e)) from None
    notes = [n for r in results for n in r]
    for n in notes:
        log(n)
    return notes
