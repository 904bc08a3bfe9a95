"""The depth stage: per-view depth (+ alignment) for the views SfM registered, split across processes.

One process, spawned local processes (``depth.num_processes``, a gloo group) and launched ranks
(``accelerate launch`` / ``torchrun``) run the same code, :func:`_run_share`; the views of a shard go through
:func:`_run_depth_views`.  The job crosses process boundaries, so it holds plain values only."""
from __future__ import annotations

import os
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from murre.baseline import BaselineOptions
from murre.io.atomic import OUTPUT_ERRNOS, OutputError, check_free_space, os_error_message
from murre.reconstruct.config import RunOptions, _build
from murre.fingerprint import fingerprint as _hash
from murre.reconstruct.workdir import _read_json
from murre.scene import SceneError


class DepthStageError(SceneError):
    """The depth stage failed (one line)."""


def shard(items: Sequence, rank: int, world: int) -> list:
    """Round-robin shard ``rank`` of ``world`` (every item in exactly one shard, balanced)."""
    if world < 1 or not 0 <= rank < world:
        raise ValueError(f"bad shard {rank}/{world}")
    return list(items[rank::world])


def _depth_done(work: Path, name: str, fp: str) -> bool:
    from murre.predict import is_finished

    return is_finished(work, name, fp)


def _depth_stage(run, source: str, views: Sequence, image_dir: Path, sfm_fp: str) -> tuple[str, list[str]]:
    """The depth stage of a run (rank 0's part, or the only process's): the stage's fingerprint, the views
    still to compute (a view is finished when its sidecar carries the fingerprint), their depth on this
    process, spawned processes or the launched ranks, the stage's record.  Returns (fingerprint, the views
    written without depth)."""
    from murre.predict import capped_size, checkpoint_identity, depth_files

    opts, work, log = run.opts, run.work, run.log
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
        "work_dir": str(work), "image_dir": str(image_dir), "source": source, "fingerprint": depth_fp,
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
    return depth_fp, empty


def _run_depth_views(job: dict, names: Sequence[str], device: str | None = None, position: int = 0,
                     log: Callable[[str], None] = print) -> list[str]:
    """Depth for ``names`` (a shard) through :func:`murre.predict.predict_scene`, the one per-view loop;
    returns the warnings of views written without depth.  ``job`` holds plain values only (it crosses
    process boundaries)."""
    from murre.predict import predict_scene
    from murre.sparse import sparse_path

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
        from murre.baseline import BaselineSource

        bopt = _build(BaselineOptions, job["baseline"], "depth.baseline")
        bopt.min_points = min_points
        return predict_scene(BaselineSource(bopt), work, image_dir, names, views_per_batch=1,
                             desc=f"depth (baseline){tag}", **common).notes

    # Murre
    from murre.predict import pipeline_from_config

    if job.get("deterministic"):
        _deterministic_torch(int((job.get("model") or {}).get("seed") or 0))
    mcfg = dict(job["model"])
    if device is not None:
        mcfg["device"] = device
    vpb = int(mcfg.get("views_per_batch") or 4)
    seed = int(mcfg.get("seed") or 0)
    from murre.model.loading import CheckpointError

    try:
        pipe, kwargs = pipeline_from_config(mcfg)
    except (CheckpointError, ValueError, OSError) as e:
        raise DepthStageError(f"{mcfg.get('checkpoint')}: cannot load the Murre checkpoint "
                              f"({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    cond = job.get("conditioning") or {}  # conditioning.* overrides: call arguments (the loaded config is kept)
    conditioning = {"knn_k": None if cond.get("knn_k") is None else int(cond["knn_k"]),
                    "use_distance": None if cond.get("use_distance") is None else bool(cond["use_distance"]),
                    "keep_near_outliers": None if cond.get("keep_near_outliers") is None
                    else bool(cond["keep_near_outliers"])}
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
