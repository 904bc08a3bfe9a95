"""Depth for every view of a scene, written to the work folder (resumable, atomic writes).

Per view ``<name>`` (names keep their sub-folders, like ``murre.sparse.sparse_path``)::

    OUT/depth/<name>.npy              float32 (H, W) depth in SfM units (what fusion reads)
    OUT/depth/<name>.uncertainty.npy  float32 (H, W) ensemble MAD in SfM units (ensemble_size > 1)
    OUT/depth/<name>.color.png        colour-mapped depth (P2-P98 range) for looking at
    OUT/depth/<name>.depth16.png      uint16 depth, depth = value * png16_scale (scale in the JSON)
    OUT/depth/<name>.json             scale, normalisation, alignment, settings, timings; written last,
                                      so its presence marks the view as finished

Every file is written to a temporary sibling and renamed into place (``os.replace``), so an interrupted
run never leaves a half-written file, and a rerun skips the finished views.
"""
from __future__ import annotations

import json
import os
import tempfile
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

__all__ = ["DepthFiles", "depth_files", "is_finished", "depth_to_png16", "colorize_depth", "write_depth_outputs",
           "load_depth", "view_generator", "predict_scene", "SceneSummary", "pipeline_from_config",
           "PREDICT_KEYS"]

PNG16_MAX = 65535


@dataclass(frozen=True)
class DepthFiles:
    depth: Path
    uncertainty: Path
    color: Path
    png16: Path
    meta: Path


def depth_files(work_dir: Path | str, name: str) -> DepthFiles:
    base = Path(work_dir) / "depth" / name
    return DepthFiles(depth=Path(f"{base}.npy"), uncertainty=Path(f"{base}.uncertainty.npy"),
                      color=Path(f"{base}.color.png"), png16=Path(f"{base}.depth16.png"),
                      meta=Path(f"{base}.json"))


def is_finished(work_dir: Path | str, name: str) -> bool:
    f = depth_files(work_dir, name)
    return f.meta.is_file() and f.depth.is_file()


def _atomic(path: Path, write: Callable[[str], None]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp_", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def _save_npy(path: Path, arr: np.ndarray) -> Path:
    def w(tmp):
        with open(tmp, "wb") as f:
            np.save(f, arr)
    return _atomic(path, w)


def _save_png(path: Path, img: np.ndarray) -> Path:
    import cv2

    def w(tmp):
        if not cv2.imwrite(tmp, img):
            raise OSError(f"{path}: cannot write PNG")
    return _atomic(path, w)


def depth_to_png16(depth: np.ndarray) -> tuple[np.ndarray, float]:
    """(uint16 image, scale) with ``depth ~ value * scale``; the view's max depth maps to 65535 (never
    overflows); non-finite or non-positive depth -> 0."""
    d = np.asarray(depth, dtype=np.float64)
    ok = np.isfinite(d) & (d > 0)
    dmax = float(d[ok].max()) if ok.any() else 0.0
    scale = dmax / PNG16_MAX if dmax > 0 else 1.0
    out = np.zeros(d.shape, np.uint16)
    out[ok] = np.clip(np.rint(d[ok] / scale), 0, PNG16_MAX).astype(np.uint16)
    return out, scale


def colorize_depth(depth: np.ndarray, cmap: str = "Spectral") -> np.ndarray:
    """(H, W, 3) uint8 RGB: depth between its P2 and P98 through a matplotlib colormap (near = red)."""
    from matplotlib import colormaps

    d = np.asarray(depth, dtype=np.float64)
    ok = np.isfinite(d) & (d > 0)
    if ok.any():
        lo, hi = np.percentile(d[ok], [2, 98])
    else:
        lo, hi = 0.0, 1.0
    t = np.clip((d - lo) / max(hi - lo, 1e-12), 0, 1)
    rgb = colormaps[cmap](np.where(ok, t, 0.0))[..., :3]
    rgb[~ok] = 0
    return (rgb * 255 + 0.5).astype(np.uint8)


def write_depth_outputs(work_dir: Path | str, name: str, output, settings: dict | None = None) -> DepthFiles:
    """Write one view's files (see module docstring); the JSON sidecar last."""
    f = depth_files(work_dir, name)
    depth = np.asarray(output.depth, dtype=np.float32)
    _save_npy(f.depth, depth)
    if output.uncertainty is not None:
        _save_npy(f.uncertainty, np.asarray(output.uncertainty, dtype=np.float32))
    elif f.uncertainty.exists():  # a stale file from an earlier ensemble run would mislead
        f.uncertainty.unlink()
    png16, scale = depth_to_png16(depth)
    _save_png(f.png16, png16)
    _save_png(f.color, colorize_depth(depth)[..., ::-1].copy())  # OpenCV writes BGR
    meta = {
        "name": name,
        "height": int(depth.shape[0]),
        "width": int(depth.shape[1]),
        "units": "sfm",
        "png16_scale": scale,
        "png16_note": "depth = value * png16_scale; 0 = invalid",
        "normalization": {"d_min": output.normalization.d_min, "d_max": output.normalization.d_max},
        "alignment": asdict(output.alignment),
        "has_uncertainty": output.uncertainty is not None,
        "settings": settings or {},
        "timings": output.timings,
    }
    _atomic(f.meta, lambda tmp: Path(tmp).write_text(json.dumps(meta, indent=2)))
    return f


def load_depth(work_dir: Path | str, name: str) -> np.ndarray:
    return np.load(depth_files(work_dir, name).depth, allow_pickle=False)


def view_generator(seed: int, name: str, device: str = "cpu"):
    """A generator seeded from (seed, view name): a view's noise does not depend on batching or on
    which other views were already finished."""
    import torch

    return torch.Generator(device=device).manual_seed((int(seed) * 1_000_003 + zlib.crc32(name.encode())) % 2**63)


@dataclass
class SceneSummary:
    predicted: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)


def _load_image(path: Path) -> np.ndarray:
    """RGB uint8 on COLMAP's pixel grid (EXIF ignored; grayscale/RGBA/16-bit handled): see ``murre.vis.read_rgb``."""
    from murre.vis import read_rgb

    if not path.is_file():
        raise FileNotFoundError(f"{path}: image not found")
    return read_rgb(path)


def predict_scene(pipe, work_dir: Path | str, image_dir: Path | str, names: Sequence[str],
                  views_per_batch: int = 4, overwrite: bool = False, seed: int = 0, progress: bool = True,
                  **predict_kwargs) -> SceneSummary:
    """Predict and write depth for ``names`` (images under ``image_dir``, points from
    ``work_dir/sparse/<name>.npz``); finished views are skipped unless ``overwrite``.

    ``views_per_batch`` views are loaded and passed to ``pipe.predict_views`` together (their UNet/VAE
    calls are batched, ``batch_size`` items at a time).  ``predict_kwargs`` go to ``predict_views``
    (num_inference_steps, ensemble_size, processing_resolution, alignment, max_depth, batch_size, ...).
    """
    from tqdm.auto import tqdm

    from murre.sparse import load_view_points, sparse_path

    if views_per_batch < 1:
        raise ValueError(f"views_per_batch must be >= 1, got {views_per_batch}")
    work_dir, image_dir = Path(work_dir), Path(image_dir)
    missing = [str(sparse_path(work_dir, n)) for n in names if not sparse_path(work_dir, n).is_file()]
    if missing:
        more = f" (+{len(missing) - 3} more)" if len(missing) > 3 else ""
        raise FileNotFoundError(f"sparse points missing for {len(missing)} view(s): {', '.join(missing[:3])}{more}")
    summary = SceneSummary()
    todo = []
    for n in names:
        (todo if overwrite or not is_finished(work_dir, n) else summary.skipped).append(n)
    settings = {k: v for k, v in predict_kwargs.items()
                if k != "show_progress_bar" and isinstance(v, (int, float, str, bool, type(None)))}
    settings.update(seed=seed, scheduler=type(pipe.scheduler).__name__, dtype=str(pipe.unet.dtype))
    bar = tqdm(total=len(names), initial=len(summary.skipped), desc="depth", unit="view", disable=not progress)
    for s in range(0, len(todo), views_per_batch):
        batch = todo[s:s + views_per_batch]
        images = [_load_image(image_dir / n) for n in batch]
        points = [load_view_points(sparse_path(work_dir, n)) for n in batch]
        outputs = pipe.predict_views(images, points, generator=[view_generator(seed, n) for n in batch],
                                     **{"show_progress_bar": False, **predict_kwargs})
        for n, out in zip(batch, outputs):
            write_depth_outputs(work_dir, n, out, settings)
            summary.predicted.append(n)
        bar.update(len(batch))
    bar.close()
    return summary


PREDICT_KEYS = ("num_inference_steps", "ensemble_size", "processing_resolution", "match_input_resolution",
                "alignment", "max_depth", "batch_size")
_RUNTIME_KEYS = ("checkpoint", "device", "dtype", "channels_last", "scheduler", "views_per_batch", "seed")


def pipeline_from_config(cfg) -> tuple:
    """``configs/model/murre.yaml`` (any mapping) -> (pipeline, predict kwargs for predict_scene/predict_views).

    ``None`` values keep the checkpoint's defaults; unknown keys raise ``ValueError``.
    """
    from murre.pipeline import MurrePipeline

    cfg = dict(cfg)
    unknown = sorted(set(cfg) - set(PREDICT_KEYS) - set(_RUNTIME_KEYS))
    if unknown:
        raise ValueError(f"unknown model config keys: {', '.join(unknown)}")
    if not cfg.get("checkpoint"):
        raise ValueError("model config: checkpoint is not set (a local Murre checkpoint folder)")
    pipe = MurrePipeline.from_pretrained(cfg["checkpoint"], device=cfg.get("device"), dtype=cfg.get("dtype", "auto"),
                                         channels_last=cfg.get("channels_last"))
    if cfg.get("scheduler"):
        pipe.set_scheduler(cfg["scheduler"])
    kwargs = {k: cfg[k] for k in PREDICT_KEYS if cfg.get(k) is not None}
    return pipe, kwargs
