"""The depth stage alone on a work folder (``scripts/predict_depth.py``): Murre depth for every view whose SfM
points are there, resumable, on one process or across launched ranks.

The options are reconstruct's (:class:`~murre.reconstruct.config.RunOptions`, the one schema): ``model.*`` builds
the pipeline as the depth stage of a run does (:func:`murre.depth.predict.pipeline_from_config`),
``depth.max_resolution`` caps the maps, ``depth.barrier_timeout_s`` bounds a launched run's waits, ``work_dir``
(default ``SCENE/murre``), ``progress`` and ``force`` (``[depth]`` or ``[all]``: recompute finished views) apply;
the other keys are accepted and not used.  The views and images come from the SfM stage's result
(:func:`murre.sfm.load_sfm`), or, with ``image_dir``, from the ``.npz`` files under ``WORK/sparse``.

Every error is a one-line :class:`~murre.core.errors.UsageError` (the entry point's exit status 2): no SfM
run, no sparse points, unknown view names, no checkpoint or a broken one, a non-finite prediction, an unwritable
output, and under a launcher another process's failure (:class:`~murre.depth.distributed.GroupError`).
"""
from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Callable, Sequence

from murre.core.errors import ConfigError, SceneError, UsageError
from murre.core.lock import work_lock
from murre.core.schema import to_plain
from murre.depth.distributed import view_group
from murre.depth.predict import check_checkpoint, is_finished, pipeline_from_config, predict_scene, scene_fingerprint
from murre.reconstruct.config import RunOptions
from murre.scene import views_from_reconstruction
from murre.sfm import load_sfm

__all__ = ["predict_depth", "views_from_sfm", "views_from_sparse"]


def views_from_sfm(work_dir: Path) -> tuple[Path, list[str]]:
    """The SfM stage's (pinhole) image folder and its registered views (SfmError when there is no SfM run)."""
    try:
        res = load_sfm(work_dir)
        return Path(res.image_dir), [v.name for v in views_from_reconstruction(res.reconstruction)]
    except UsageError:
        raise
    except ValueError as e:  # a library's own complaint about the model: one line naming the folder
        raise SceneError(f"{work_dir}: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None


def views_from_sparse(work_dir: Path) -> list[str]:
    """The views with sparse points, ``WORK/sparse/<name>.npz`` (names keep their sub-folders)."""
    root = work_dir / "sparse"
    if not root.is_dir():
        raise SceneError(f"{root}: no sparse points folder (run the sparse-depth stage first)")
    return sorted(p.relative_to(root).as_posix()[:-len(".npz")] for p in root.rglob("*.npz")
                  if not p.name.startswith("."))


def predict_depth(scene_dir: Path, opts: RunOptions, *, image_dir: Path | None = None,
                  names: Sequence[str] | None = None, log: Callable[[str], None] = print) -> bool:
    """Depth for the scene's views (``names``: only these) with ``opts``' model; True when every view is finished
    (on one process always; under a launcher: what rank 0 counts after every rank wrote its share, True on the
    other ranks).  Raises a one-line UsageError (see the module docstring)."""
    model = to_plain(opts.model)
    if not model.get("checkpoint"):
        raise ConfigError("model.checkpoint is not set: pass model.checkpoint=PATH (a local Murre checkpoint "
                          "folder) or set MURRE_CHECKPOINT")
    checkpoint = Path(str(model["checkpoint"]))
    model["checkpoint"] = str(checkpoint)
    check_checkpoint(checkpoint)  # before anything else: a missing or broken checkpoint is found at once
    work_dir = Path(opts.work_dir) if opts.work_dir else Path(scene_dir) / "murre"
    if image_dir is not None:
        image_dir, all_names = Path(image_dir), views_from_sparse(work_dir)
    else:
        image_dir, all_names = views_from_sfm(work_dir)
    if names:
        unknown = sorted(set(names) - set(all_names))
        if unknown:
            raise UsageError(f"unknown view names: {', '.join(unknown)} (not in {work_dir / 'sparse'})")
        all_names = [n for n in all_names if n in set(names)]
    if not all_names:
        raise SceneError(f"{work_dir}: no views to predict")

    # under a launcher the ranks meet twice (views listed, views written); a rank's error reaches the others
    group = view_group(opts.depth.barrier_timeout_s, steps=2)
    if group is None:
        with work_lock(work_dir):  # the lock every writer of a work folder takes
            return _predict(opts, model, None, work_dir, image_dir, all_names, log)
    with group.guard(), (work_lock(work_dir) if group.is_main else contextlib.nullcontext()):  # rank 0 holds it
        return _predict(opts, model, group, work_dir, image_dir, all_names, log)


def _predict(opts: RunOptions, model: dict, group, work_dir: Path, image_dir: Path, names: list[str],
             log: Callable[[str], None]) -> bool:
    all_names = list(names)
    overwrite, max_resolution = "depth" in opts.force, opts.depth.max_resolution
    if group is not None and group.device is not None and str(model["device"]) in ("auto", "cuda"):
        model["device"] = group.device  # cuda:<local rank>
    try:  # the model as the depth stage of reconstruct builds it (one code path, one set of knobs)
        pipe, kwargs = pipeline_from_config(model)
    except UsageError:
        raise
    except ValueError as e:
        raise ConfigError(str(e).splitlines()[0] if str(e) else type(e).__name__) from None
    seed, views_per_batch = int(model["seed"]), int(model["views_per_batch"])
    cond = to_plain(opts.conditioning)  # conditioning.* (None: the checkpoint's), call arguments as in the depth stage
    fp = scene_fingerprint(pipe, model["checkpoint"], seed=seed, max_resolution=max_resolution, conditioning=cond,
                           **kwargs)
    if group is not None:
        # every rank lists the views unfinished for this source before any rank writes one, then takes its share
        todo = [n for n in names if overwrite or not is_finished(work_dir, n, fp)]
        group.barrier("views listed")
        names = group.split(todo)
    try:
        summary = predict_scene(pipe, work_dir, image_dir, names, views_per_batch=views_per_batch,
                                overwrite=overwrite, seed=seed, progress=bool(opts.progress),
                                checkpoint=model["checkpoint"], max_resolution=max_resolution, log=log,
                                conditioning=cond, **kwargs)
    except UsageError:  # non-finite predictions, unwritable outputs, truncated images (group.guard tells the others)
        raise
    except (FileNotFoundError, ValueError) as e:  # a file the SfM stage should have written
        raise SceneError(str(e).splitlines()[0] if str(e) else type(e).__name__) from None
    if summary.capped:
        log(f"[depth] {len(summary.capped)} view(s) larger than max_resolution={max_resolution} px: depth at "
            f"the capped size (e.g. {summary.capped[0]})")
    if group is not None:
        log(f"[rank {group.rank}/{group.world}] predicted {len(summary.predicted)} view(s)")
        group.barrier("views written")  # every rank's views are written
        if not group.is_main:
            return True
        done = sum(is_finished(work_dir, n, fp) for n in all_names)
        log(f"{done} of {len(all_names)} view(s) finished across {group.world} processes; depth in {work_dir / 'depth'}")
        return done == len(all_names)
    log(f"predicted {len(summary.predicted)} view(s), skipped {len(summary.skipped)} finished with this "
        f"checkpoint and settings; depth in {work_dir / 'depth'}")
    return True
