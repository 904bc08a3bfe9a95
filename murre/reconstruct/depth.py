"""reconstruct's depth stage: the stage's fingerprint, the views still to compute, their depth on this process,
spawned processes or the launched ranks (:mod:`murre.depth.stage`), the stage's record (:mod:`murre.core.stages`)."""
from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path
from typing import Sequence

import numpy as np

from murre.core.atomic import check_free_space, read_json
from murre.core.fingerprint import fingerprint as _hash
from murre.depth.baseline import BaselineSource
from murre.depth.conditioning import ConditioningConfig
from murre.depth.options import DepthOptions, ModelOptions
from murre.depth.predict import capped_size, checkpoint_identity, depth_files, is_finished
from murre.depth.stage import DepthStageError, depth_job, run_sharded, run_share, run_views


def depth_stage(run, source: str, views: Sequence, image_dir: Path, sfm_fp: str, options: DepthOptions,
                model: ModelOptions, conditioning: ConditioningConfig, progress: bool = True,
                deterministic: bool = False) -> tuple[str, list[str]]:
    """The depth stage of a run (rank 0's part, or the only process's): the stage's fingerprint, the views
    still to compute (a view is finished when its sidecar carries the fingerprint), their depth on this
    process, spawned processes or the launched ranks, the stage's record in ``run.records``.  Returns
    (fingerprint, the views written without depth)."""
    work, log = run.work, run.log
    t0 = time.perf_counter()
    cond = asdict(conditioning)
    if source == "murre":
        # (the fingerprint keeps the layout it had when max_depth was a model key: existing depth stays valid)
        mdl = {k: v for k, v in asdict(model).items() if k not in ("views_per_batch", "device", "channels_last")}
        mdl["max_depth"] = cond["max_depth"]
        src_fp = {"model": mdl, "checkpoint": checkpoint_identity(str(model.checkpoint)),
                  "conditioning": {k: v for k, v in cond.items() if k != "max_depth"}}
    else:
        src_fp = {"baseline": BaselineSource(options.baseline, conditioning).depth_settings()}
    if conditioning.knn_k == 0 or (source == "baseline" and src_fp["baseline"]["knn_k"] == 0):
        log("[depth] conditioning.knn_k=0: KNN densification is off (the paper's k = 0 ablation): the depth "
            + ("model sees only the SfM pixels" if source == "murre" else "is the SfM points' pixels alone, so "
               "fusion gets little depth"))
    cap = int(options.max_resolution)
    capped = [v for v in views if cap and max(v.width, v.height) > cap]
    # the cap changes the depth of the views it shrinks only: their sizes are in the fingerprint
    depth_fp = _hash([sfm_fp, source, options.min_points, src_fp]
                     + ([{v.name: capped_size(v.width, v.height, cap) for v in capped}] if capped else []))
    forced = "depth" in run.records.force
    todo = [v for v in views if forced or not is_finished(work, v.name, depth_fp)]
    job = depth_job(work, image_dir, views, source, depth_fp, options, model, conditioning, progress=progress,
                    deterministic=deterministic)
    names = [v.name for v in todo]
    if capped:
        big = max(capped, key=lambda v: v.width * v.height)
        log(f"[depth] {len(capped)} view(s) larger than depth.max_resolution={cap} px are computed downscaled, e.g. "
            f"{big.name!r} {big.width}x{big.height} -> {'x'.join(map(str, capped_size(big.width, big.height, cap)))} "
            f"(depth.max_resolution=0 keeps the full size)")
    if names:
        run.records.require("depth")
        need = sum(13 * np.prod(capped_size(v.width, v.height, cap)) for v in todo)  # npy + uncertainty + PNGs
        check_free_space(work / "depth", int(need), f"the depth maps of {len(todo)} view(s)")
        log(f"[depth] {source}: {len(names)} view(s) to compute, {len(views) - len(names)} finished")
    with run.records.running("depth", [work / "depth"]):
        if run.group is not None:  # launched (accelerate launch / torchrun): every rank takes its share
            run.group.broadcast("depth job", {"job": job, "names": names})  # the other ranks wait for it
            log(f"[depth] {len(names)} view(s) split across {run.group.world} processes (accelerate)")
            run_share(run.group, job, names, log)
        elif names:
            world = min(options.num_processes, len(names))
            if world > 1:
                run_sharded(job, names, world, log)
            else:
                run_views(job, names, log=log)
    missing = [v.name for v in views if not is_finished(work, v.name, depth_fp)]
    if missing:
        raise DepthStageError(f"{depth_files(work, missing[0]).meta}: depth of {len(missing)} view(s) not written")
    metas = [read_json(depth_files(work, v.name).meta) or {} for v in views]
    empty = [m.get("name") for m in metas if m.get("settings", {}).get("note")]
    al = [m.get("alignment") or {} for m in metas if not m.get("settings", {}).get("note")]
    inl = [a.get("num_inliers", 0) / a["num_points"] for a in al if a.get("num_points")]
    fallbacks = sum(1 for a in al if a.get("fallback"))
    run.records.done("depth", depth_fp, time.perf_counter() - t0, cached=not todo, source=source, views=len(views),
                     computed=len(todo), empty_views=empty,
                     alignment={"method": al[0].get("method") if al else None,
                                "mean_inlier_fraction": float(np.mean(inl)) if inl else None, "fallbacks": fallbacks})
    return depth_fp, empty
