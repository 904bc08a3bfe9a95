"""Validation through the real inference pipeline, beside the model's own input.

Per view: :meth:`MurrePipeline.predict_views` (its conditioning, DDIM loop, de-normalisation and
alignment to the raw sparse depth -- exactly what inference runs) gives the predicted depth; the
KNN-densified conditioning the model was given, de-normalised with the same (d_min, d_max) and aligned
to the sparse depth the same way, is the baseline.  Both are scored against the GT depth (in SfM units)
with :func:`murre.evaluation.metrics.depth_metrics`, so a log shows whether the model beats its input.
"""
from __future__ import annotations

import warnings
from typing import Sequence

import numpy as np
import torch

from murre.core.vis import colorize, draw_points
from murre.depth.align import align_depth
from murre.evaluation.metrics import depth_metrics

__all__ = ["evaluate_batch", "evaluate_dataset", "summarize", "visual_row", "REPORTED"]

REPORTED = ("abs_rel", "delta1", "rmse")


@torch.no_grad()
def evaluate_batch(pipe, batch: dict, num_inference_steps: int | None = None, ensemble_size: int | None = None,
                   alignment: str | None = None, seed: int = 0, keep_arrays: bool = False,
                   max_depth: float | None = None, keep_outputs: bool = False) -> list[dict]:
    """Score every view of a collated batch (see :func:`murre.datasets.base.make_sample`).
    ``num_inference_steps`` / ``ensemble_size`` / ``alignment``: None = the pipeline's defaults
    (:meth:`MurrePipeline.inference_defaults`; the KNN input is aligned the same way).  ``max_depth``: the
    training conditioning's (the pipeline clips the sparse depth the same way).  ``keep_outputs``: each
    result also holds the pipeline's :class:`MurrePipelineOutput` (``"output"``)."""
    if alignment is None:
        alignment = pipe.inference_defaults().alignment
    images = ((batch["image"].detach().float().cpu() + 1.0) / 2.0).clamp(0.0, 1.0)
    sparse = batch["sparse_depth"][:, 0].detach().float().cpu().numpy()
    gt = batch["gt_depth"][:, 0].detach().float().cpu().numpy()
    dense = batch["dense"][:, 0].detach().float().cpu().numpy()
    d_min = batch["d_min"].detach().float().cpu().numpy()
    d_max = batch["d_max"].detach().float().cpu().numpy()
    names = batch.get("name", [str(i) for i in range(len(images))])
    gens = [torch.Generator().manual_seed(int(seed) + i) for i in range(len(images))]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # alignment fallbacks on degenerate untrained predictions
        outs = pipe.predict_views(list(images), list(sparse), num_inference_steps=num_inference_steps,
                                  ensemble_size=ensemble_size, processing_resolution=0, alignment=alignment,
                                  generator=gens, show_progress_bar=False, max_depth=max_depth)
        results = []
        for i, out in enumerate(outs):
            valid = gt[i] > 0
            knn = dense[i] * (d_max[i] - d_min[i]) + d_min[i]
            knn_aligned, _ = align_depth(knn, sparse[i], sparse[i] > 0, method=alignment)
            r = {"name": names[i],
                 "model": depth_metrics(out.depth, gt[i], valid),
                 "knn": depth_metrics(knn_aligned, gt[i], valid)}
            if keep_outputs:
                r["output"] = out
            if keep_arrays:
                r.update(image=images[i].permute(1, 2, 0).numpy(), sparse=sparse[i], dense=knn, pred=out.depth,
                         gt=gt[i])
            results.append(r)
    return results


def summarize(results: Sequence[dict], keys: Sequence[str] = REPORTED) -> dict[str, float]:
    """Mean over views of each metric, for the model (``abs_rel`` ...) and the KNN input (``knn_abs_rel`` ...)."""
    out: dict[str, float] = {"num_views": float(len(results))}
    for k in keys:
        for who, prefix in (("model", ""), ("knn", "knn_")):
            vals = [r[who][k] for r in results if np.isfinite(r[who][k])]
            out[prefix + k] = float(np.mean(vals)) if vals else float("nan")
    return out


@torch.no_grad()
def evaluate_dataset(pipe, dataset, batch_size: int = 4, num_inference_steps: int | None = None,
                     ensemble_size: int | None = None, alignment: str | None = None, seed: int = 0,
                     max_views: int | None = None, max_depth: float | None = None) -> tuple[dict, list[dict]]:
    """Evaluate every frame of a :class:`murre.datasets.base.FrameDataset` (no augmentation); None settings:
    the pipeline's defaults (:func:`evaluate_batch`)."""
    from torch.utils.data import default_collate

    n = len(dataset) if max_views is None else min(len(dataset), int(max_views))
    results: list[dict] = []
    for s in range(0, n, batch_size):
        batch = default_collate([dataset[(i, seed + i)] for i in range(s, min(n, s + batch_size))])
        results += evaluate_batch(pipe, batch, num_inference_steps, ensemble_size, alignment, seed + s,
                                  max_depth=max_depth)
    return summarize(results), results


def visual_row(r: dict, height: int | None = None) -> np.ndarray:
    """image | sparse points | condition | prediction | GT | AbsRel error, as one uint8 RGB row."""

    img = (np.clip(r["image"], 0, 1) * 255).astype(np.uint8)
    gt, valid = r["gt"], r["gt"] > 0
    lo, hi = (np.percentile(gt[valid], [2, 98]) if valid.any() else (0.0, 1.0))
    rows, cols = np.nonzero(r["sparse"] > 0)
    pts = draw_points(img, cols + 0.5, rows + 0.5, r["sparse"][rows, cols], radius=1)
    err = np.where(valid, np.abs(r["pred"] - gt) / np.maximum(gt, 1e-6), 0.0)
    panels = [img, pts, colorize(r["dense"], vmin=lo, vmax=hi), colorize(r["pred"], vmin=lo, vmax=hi),
              colorize(gt, valid, vmin=lo, vmax=hi), colorize(err, valid, vmin=0.0, vmax=0.2, cmap="magma")]
    return np.concatenate(panels, axis=1)
