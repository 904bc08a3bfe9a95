"""The depth stage: per-view depth (+ alignment) for the views SfM registered, split across processes.

One process, spawned local processes (``depth.num_processes``, a gloo group) and launched ranks
(``accelerate launch`` / ``torchrun``) run the same code, :func:`_run_share`; the views of a shard go through
:func:`_run_depth_views`.  The job crosses process boundaries, so it holds plain values only."""
from __future__ import annotations

import os
from dataclasses import asdict
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from murre.baseline import BaselineOptions
from murre.io.atomic import OUTPUT_ERRNOS, OutputError, os_error_message
from murre.reconstruct.config import RunOptions, _build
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
