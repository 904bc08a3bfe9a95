"""Depth for every view of a scene, written to the work folder (resumable, atomic writes).

Per view ``<name>`` (names keep their sub-folders, like ``murre.depth.sparse.sparse_path``)::

    OUT/depth/<name>.npy              float32 (H, W) depth in SfM units (what fusion reads)
    OUT/depth/<name>.uncertainty.npy  float32 (H, W) ensemble MAD in SfM units (ensemble_size > 1)
    OUT/depth/<name>.color.png        colour-mapped depth (P2-P98 range) for looking at
    OUT/depth/<name>.depth16.png      uint16 depth, depth = value * png16_scale (scale in the JSON)
    OUT/depth/<name>.json             scale, normalisation, alignment, settings, timings; written last,
                                      so its presence marks the view as finished

Every file is written to a temporary sibling and renamed into place (:mod:`murre.core.atomic`), so an
interrupted run never leaves a half-written file.  The sidecar records the depth source's fingerprint
(checkpoint files and every option that changes the result, :func:`source_fingerprint`) and each
array file's size and hash: a rerun skips a view only when both still match, so depth from another
checkpoint or other settings, or a file replaced or truncated since, is recomputed.

A prediction that is not finite everywhere (corrupt weights, an overflow) is an error naming the
checkpoint (:class:`NonFiniteDepthError`), raised before anything of that batch is written: good depth
on disk is never replaced by NaN.
"""
from __future__ import annotations

import json
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from murre.core.atomic import atomic_json, atomic_write, file_record, read_json, record_matches
from murre.core.errors import ConfigError, SceneError, UsageError
from murre.core.fingerprint import fingerprint as _hash
from murre.core.memory import check_fits
from murre.core.schema import build_options, to_plain
from murre.depth.align import Alignment
from murre.depth.baseline import DepthOutput
from murre.depth.conditioning import Normalization
from murre.depth.options import PREDICT_KEYS, ModelOptions
from murre.depth.sparse import load_view_points, sparse_path
from murre.scene.images import read_rgb, verify_image

__all__ = ["DepthFiles", "depth_files", "is_finished", "depth_to_png16", "colorize_depth", "write_depth_outputs",
           "load_depth", "view_generator", "predict_scene", "SceneSummary", "pipeline_from_config",
           "PREDICT_KEYS", "ModelOptions", "model_options", "NonFiniteDepthError", "check_finite_outputs",
           "checkpoint_identity", "source_fingerprint", "check_checkpoint", "capped_size", "resize_view"]

PNG16_MAX = 65535


class NonFiniteDepthError(UsageError):
    """A depth prediction has NaN/inf values (one line naming the checkpoint and the view)."""


def capped_size(width: int, height: int, max_resolution: int | None) -> tuple[int, int]:
    """(w, h) with the longer side at most ``max_resolution`` (aspect kept, rounded); 0/None: unchanged."""
    if not max_resolution or max(width, height) <= max_resolution:
        return int(width), int(height)
    s = max_resolution / max(width, height)
    return max(1, int(round(width * s))), max(1, int(round(height * s)))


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


def is_finished(work_dir: Path | str, name: str, fingerprint: str | None = None) -> bool:
    """Whether view ``name`` has finished depth files.

    Without ``fingerprint``: its sidecar and depth map exist (what fusion and the report need).  With it:
    the sidecar carries that source fingerprint and every array file is still the one it recorded (size,
    then hash when the mtime moved), so depth from another source or a replaced/truncated file is not.
    """
    f = depth_files(work_dir, name)
    if not (f.meta.is_file() and f.depth.is_file()):
        return False
    if fingerprint is None:
        return True
    meta = read_json(f.meta)
    if not isinstance(meta, dict) or meta.get("settings", {}).get("fingerprint") != fingerprint:
        return False
    files = meta.get("files") or {}
    if not record_matches(f.depth, files.get("depth")):
        return False
    return not meta.get("has_uncertainty") or record_matches(f.uncertainty, files.get("uncertainty"))


def _save_npy(path: Path, arr: np.ndarray) -> Path:
    def w(tmp):
        with open(tmp, "wb") as f:
            np.save(f, arr)
    return atomic_write(path, w)


def _save_png(path: Path, img: np.ndarray) -> Path:
    import cv2

    def w(tmp):
        if not cv2.imwrite(tmp, img):
            raise OSError(f"{path}: cannot write PNG")
    return atomic_write(path, w)


def _nonfinite_fraction(a) -> float:
    a = np.asarray(a)
    return float((~np.isfinite(a)).mean()) if a.size else 0.0


def check_finite_outputs(outputs: Sequence, names: Sequence[str], source: str) -> None:
    """Raise :class:`NonFiniteDepthError` naming ``source`` (the checkpoint) when any output's depth or
    uncertainty has NaN/inf values.  Called before a batch is written, so nothing of it is."""
    for n, out in zip(names, outputs):
        bad = _nonfinite_fraction(out.depth)
        unc = getattr(out, "uncertainty", None)
        bad_u = _nonfinite_fraction(unc) if unc is not None else 0.0
        if bad > 0 or bad_u > 0:
            what = f"{100 * bad:.0f} % of the depth" if bad > 0 else f"{100 * bad_u:.0f} % of the uncertainty"
            raise NonFiniteDepthError(
                f"{source}: the model predicted non-finite values (NaN/inf) for view {n!r} ({what}); the "
                f"checkpoint's weights are probably corrupt. No depth was written for this batch; existing "
                f"depth files are kept")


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
    """Write one view's files (see module docstring); the JSON sidecar last.

    Non-finite depth or uncertainty is refused (:class:`NonFiniteDepthError`) before any file is written."""
    f = depth_files(work_dir, name)
    depth = np.asarray(output.depth, dtype=np.float32)
    check_finite_outputs([output], [name], str((settings or {}).get("checkpoint") or (settings or {}).get("source")
                                               or "depth source"))
    _save_npy(f.depth, depth)
    files = {"depth": file_record(f.depth)}
    if output.uncertainty is not None:
        _save_npy(f.uncertainty, np.asarray(output.uncertainty, dtype=np.float32))
        files["uncertainty"] = file_record(f.uncertainty)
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
        "files": files,
        "timings": output.timings,
    }
    atomic_json(f.meta, meta, indent=2, sort_keys=False)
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
    capped: list[str] = field(default_factory=list)  # views whose depth was computed at a capped size
    empty: list[str] = field(default_factory=list)  # views written without depth (too few SfM points)
    notes: list[str] = field(default_factory=list)  # the warnings logged for them


def _load_image(path: Path) -> np.ndarray:
    """RGB float32 in [0, 1] on COLMAP's pixel grid (EXIF ignored; grayscale/RGBA/16-bit handled): see
    :func:`murre.scene.images.read_rgb`.  A missing, unreadable or truncated image is a :class:`SceneError`
    naming the file (:func:`murre.scene.images.verify_image`)."""

    if not path.is_file():
        raise SceneError(f"{path}: image not found")
    try:
        verify_image(path)
        return read_rgb(path)
    except SceneError:
        raise
    except ValueError as e:
        raise SceneError(str(e)) from None


def checkpoint_identity(path: Path | str) -> dict:
    """The checkpoint folder's resolved path and a hash of its weight/config files' sizes and mtimes:
    replacing, editing or re-exporting a file changes it."""
    p = Path(path).expanduser()
    if not p.is_dir():
        raise SceneError(f"{p}: model.checkpoint is not a folder")
    files = {}
    for q in sorted(p.rglob("*")):
        if q.is_file() and q.suffix in (".json", ".safetensors", ".bin", ".pt", ".txt"):
            st = q.stat()
            files[q.relative_to(p).as_posix()] = [st.st_size, st.st_mtime_ns]
    return {"path": str(p.resolve()), "files": _hash(files)}


def source_fingerprint(pipe, checkpoint: Path | str | None, settings: dict,
                       conditioning: Mapping | None = None) -> str:
    """Fingerprint of a Murre depth source: the checkpoint's identity, the pipeline's conditioning
    settings (the checkpoint config's, or ``conditioning``'s overrides of them) and ``settings`` (steps,
    ensemble, resolution, seed, scheduler, dtype, ...)."""
    cfg = getattr(pipe, "config", None)
    cond = {k: cfg.get(k) for k in ("knn_k", "use_distance") if hasattr(cfg, "get")} if cfg is not None else {}
    cond.update({k: v for k, v in (conditioning or {}).items() if k in cond and v is not None})
    ident = checkpoint_identity(checkpoint) if checkpoint is not None else None
    return _hash({"checkpoint": ident, "conditioning": cond, "settings": settings})


def _murre_settings(pipe, seed: int, predict_kwargs: dict) -> dict:
    """The settings of a Murre pipeline that change its depth (besides the checkpoint and the conditioning)."""
    settings = {k: v for k, v in predict_kwargs.items()
                if k != "show_progress_bar" and isinstance(v, (int, float, str, bool, type(None)))}
    settings.update(seed=seed, scheduler=type(pipe.scheduler).__name__, dtype=str(pipe.unet.dtype))
    return settings


def scene_fingerprint(pipe, checkpoint: Path | str | None = None, seed: int = 0, max_resolution: int | None = None,
                      conditioning: Mapping | None = None, **predict_kwargs) -> str:
    """The source fingerprint :func:`predict_scene` gives views predicted with these arguments (what
    ``is_finished(work_dir, name, fingerprint)`` checks): ranks that split the unfinished views use it."""
    cond = {k: v for k, v in (conditioning or {}).items() if v is not None}
    own = _murre_settings(pipe, seed, {**predict_kwargs, **{k: v for k, v in cond.items() if k == "max_depth"}})
    return source_fingerprint(pipe, checkpoint, {**own, "max_resolution": int(max_resolution or 0)}, cond)


def _empty_output(note: str, shape: tuple[int, int]):
    """An all-invalid depth map (a view with too few SfM points): what the sidecar records, no depth."""

    return DepthOutput(np.zeros(shape, np.float32), None, Normalization(0.0, 1.0), Alignment(method="none"),
                       {}, note=note)


def predict_scene(pipe, work_dir: Path | str, image_dir: Path | str, names: Sequence[str],
                  views_per_batch: int = 4, overwrite: bool = False, seed: int = 0, progress: bool = True,
                  checkpoint: Path | str | None = None, max_resolution: int | None = None,
                  log: Callable[[str], None] | None = None, *, fingerprint: str | None = None,
                  sizes: Mapping[str, Sequence[int]] | None = None, min_points: int | None = None,
                  conditioning: Mapping | None = None, desc: str = "depth", position: int = 0, leave: bool = True,
                  **predict_kwargs) -> SceneSummary:
    """Predict and write depth for ``names`` (images under ``image_dir``, points from
    ``work_dir/sparse/<name>.npz``): the one per-view depth loop (scripts/predict_depth.py and the depth
    stage of :mod:`murre.reconstruct` both run it).

    ``pipe`` is the depth source: a :class:`murre.MurrePipeline`, or a source that reads no image
    (``reads_images = False``, e.g. :class:`murre.depth.baseline.BaselineSource`), whose ``predict_views(None,
    points, sizes=...)`` gives the depth from the points alone and whose ``depth_settings()`` are its
    settings.

    A view is skipped when its files are finished *for this source* unless ``overwrite``: the source is
    ``fingerprint`` when given (the caller's own, e.g. reconstruct's, which chains the SfM stage's), else
    ``checkpoint``'s identity and every setting (:func:`source_fingerprint`).  ``views_per_batch`` views
    are loaded and passed to ``pipe.predict_views`` together (their UNet/VAE calls are batched,
    ``batch_size`` items at a time).  ``max_resolution`` caps the longer side of the depth maps (the
    image is downscaled first; ``None``/0: the image's size).  ``sizes`` (``name -> (w, h)``, the SfM
    cameras') makes an image of another size an error; a source that reads no image needs them.  Views
    with fewer than ``min_points`` SfM points are written without depth (a ``note`` in the sidecar and a
    warning, also in ``summary.notes``), and so are views whose source output carries a ``note``.
    ``conditioning`` (``knn_k``, ``use_distance``, ``keep_near_outliers``, ``max_depth``; None entries: the
    checkpoint's) overrides the model's conditioning as call arguments of ``predict_views`` (the loaded config
    is left as it is).  Before each batch the memory its ensemble needs is estimated and a batch that cannot
    fit is refused (ConfigError naming ``model.ensemble_size`` / ``model.batch_size``).
    ``desc``/``position``/``leave`` are the progress bar's.  ``predict_kwargs`` go to ``predict_views``
    (num_inference_steps, ensemble_size, processing_resolution, alignment, batch_size, ...).
    Non-finite predictions raise :class:`NonFiniteDepthError` before the batch is written; a missing,
    unreadable or truncated image, or one of the wrong size, raises :class:`SceneError` naming it.
    """
    from tqdm.auto import tqdm

    if views_per_batch < 1:
        raise ValueError(f"views_per_batch must be >= 1, got {views_per_batch}")
    reads_images = bool(getattr(pipe, "reads_images", True))
    if not reads_images and sizes is None:
        raise ValueError("predict_scene: a depth source that reads no image needs the views' sizes")
    work_dir, image_dir = Path(work_dir), Path(image_dir)
    missing = [str(sparse_path(work_dir, n)) for n in names if not sparse_path(work_dir, n).is_file()]
    if missing:
        more = f" (+{len(missing) - 3} more)" if len(missing) > 3 else ""
        raise FileNotFoundError(f"sparse points missing for {len(missing)} view(s): {', '.join(missing[:3])}{more}")
    cap = int(max_resolution or 0)
    cond = {k: v for k, v in (conditioning or {}).items() if v is not None}
    if reads_images:  # (max_depth, a call argument, is recorded with the settings)
        own = _murre_settings(pipe, seed, {**predict_kwargs, **{k: v for k, v in cond.items() if k == "max_depth"}})
        extra = {"checkpoint": None if checkpoint is None else str(checkpoint)}
    else:
        own, extra = dict(pipe.depth_settings()), {}
    name = str(getattr(pipe, "source_name", "murre"))
    fp = fingerprint or source_fingerprint(pipe, checkpoint, {**own, "max_resolution": cap}, cond)
    settings = {"source": name, "fingerprint": fp, "max_resolution": cap, **own, **extra}
    source = str(checkpoint) if checkpoint is not None else ("the model" if reads_images else name)
    summary = SceneSummary()
    todo = []
    for n in names:
        (todo if overwrite or not is_finished(work_dir, n, fp) else summary.skipped).append(n)

    def note(n: str, text: str) -> dict:
        summary.empty.append(n)
        summary.notes.append(f"warning: view {n!r}: {text}")
        if log is not None:
            log(summary.notes[-1])
        return {**settings, "note": text}

    bar = tqdm(total=len(names), initial=len(summary.skipped), desc=desc, unit="view", disable=not progress,
               position=position, leave=leave)
    for s in range(0, len(todo), views_per_batch):
        batch, images, points, out_sizes = [], [], [], []
        for n in todo[s:s + views_per_batch]:
            vp = load_view_points(sparse_path(work_dir, n))
            if sizes is not None:
                w, h = (int(x) for x in sizes[n])
            if min_points is not None and len(vp) < min_points:
                text = f"only {len(vp)} SfM point(s) (< min_points={min_points}): no depth"
                w2, h2 = capped_size(w, h, cap) if sizes is not None else capped_size(vp.width, vp.height, cap)
                write_depth_outputs(work_dir, n, _empty_output(text, (h2, w2)), note(n, text))
                bar.update(1)
                continue
            img = None
            if reads_images:
                img = _load_image(image_dir / n)
                if sizes is not None and img.shape[:2] != (h, w):
                    raise SceneError(f"{image_dir / n}: image is {img.shape[1]}x{img.shape[0]} but its SfM camera "
                                     f"is {w}x{h}")
                h, w = img.shape[:2]
            w2, h2 = capped_size(w, h, cap)
            if (w2, h2) != (w, h):
                if img is not None:
                    img, vp = resize_view(img, vp, w2, h2)
                summary.capped.append(f"{n!r} {w}x{h} -> {w2}x{h2}")
            batch.append(n)
            images.append(img)
            points.append(vp)
            out_sizes.append((w2, h2))
        if not batch:
            continue
        if reads_images:
            _check_memory(pipe, out_sizes, predict_kwargs)
            outputs = pipe.predict_views(images, points, generator=[view_generator(seed, n) for n in batch],
                                         **{"show_progress_bar": False, **predict_kwargs, **cond})
        else:  # the points alone, at the depth maps' sizes (the source rasterises them there)
            outputs = pipe.predict_views(None, points, sizes=out_sizes)
        check_finite_outputs(outputs, batch, source)
        for n, out in zip(batch, outputs):
            text = getattr(out, "note", None)
            write_depth_outputs(work_dir, n, out, note(n, text) if text else settings)
            if not text:
                summary.predicted.append(n)
        bar.update(len(batch))
    bar.close()
    return summary


def _check_memory(pipe, sizes: Sequence[tuple[int, int]], predict_kwargs: Mapping) -> None:
    """Refuse (ConfigError naming the model option) a batch of views whose ensemble cannot fit in memory,
    before the pipeline allocates it (:meth:`murre.MurrePipeline.memory_estimate`)."""
    estimate = getattr(pipe, "memory_estimate", None)
    if estimate is None or not sizes:
        return
    need = estimate(sizes, **predict_kwargs)
    E = predict_kwargs.get("ensemble_size") or pipe.inference_defaults().ensemble_size
    w, h = max(sizes, key=lambda s: s[0] * s[1])
    if need["members"] >= need["batch"]:
        option = f"model.ensemble_size={E}"
        what = (f"the ensemble of {len(sizes)} view(s) of up to {w}x{h} px (every member kept for the median; "
                f"model.views_per_batch sets the views)")
    else:
        bs = predict_kwargs.get("batch_size")
        option = f"model.batch_size={bs}" if bs is not None else f"model.batch_size (default: model.ensemble_size={E})"
        what = f"one decode call of that many (view, member) items at up to {w}x{h} px"
    check_fits(sum(need.values()), option, what)


def resize_view(image: np.ndarray, points, width: int, height: int):
    """(image, ViewPoints) at (width, height): INTER_AREA for the image; the points' continuous pixel
    positions scale exactly (COLMAP's convention, see :mod:`murre.depth.sparse`)."""
    import cv2

    img = cv2.resize(image, (int(width), int(height)), interpolation=cv2.INTER_AREA)
    return img, points.scaled(int(width), int(height))


def pipeline_from_config(cfg) -> tuple:
    """The model group (:class:`~murre.depth.options.ModelOptions`, or any mapping with its keys, e.g.
    ``configs/model/murre.yaml`` composed) -> (pipeline, predict kwargs for predict_scene/predict_views).

    ``None`` values keep the checkpoint's defaults; unknown keys and bad values raise
    :class:`~murre.core.errors.ConfigError` naming the key; so do settings the loaded checkpoint cannot run
    (``num_inference_steps`` above its scheduler's training timesteps).
    """
    from murre.depth.pipeline import MurrePipeline  # lazy: diffusers, torch, tqdm

    opts = model_options(cfg)
    if not opts.checkpoint:
        raise ConfigError("model.checkpoint is not set (a local Murre checkpoint folder)")
    pipe = MurrePipeline.from_pretrained(opts.checkpoint, device=opts.device, dtype=opts.dtype,
                                         channels_last=opts.channels_last)
    if opts.scheduler:
        pipe.set_scheduler(opts.scheduler)
    kwargs = opts.predict_kwargs()
    steps = kwargs.get("num_inference_steps", pipe.inference_defaults().num_inference_steps)
    most = int(getattr(pipe.scheduler.config, "num_train_timesteps", steps))
    if steps > most:
        raise ConfigError(f"model.num_inference_steps must be at most {most} (the checkpoint's scheduler was "
                          f"trained with {most} timesteps), got {steps}")
    return pipe, kwargs


def model_options(cfg, where: str = "model") -> ModelOptions:
    """:class:`ModelOptions` from a mapping (or itself), types and ranges checked (ConfigError naming the key)."""
    opts = cfg if isinstance(cfg, ModelOptions) else build_options(ModelOptions, to_plain(cfg), where)
    opts.validate(where)
    return opts


def _safetensors_complete(path: Path) -> str | None:
    """None when ``path``'s header parses and the file holds exactly the data it announces, else why not."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(8)
            if len(head) < 8:
                return "file is too short for a safetensors header"
            n = int.from_bytes(head, "little")
            if n <= 0 or n > size - 8:
                return "header length is out of range"
            header = json.loads(f.read(n))
        end = max((int(v["data_offsets"][1]) for k, v in header.items() if k != "__metadata__"), default=0)
    except (OSError, ValueError, KeyError, TypeError) as e:
        return f"unreadable header ({str(e).splitlines()[0] if str(e) else type(e).__name__})"
    if size != 8 + n + end:
        return f"truncated or padded: {size} bytes, the header announces {8 + n + end}"
    return None


def check_checkpoint(path: Path | str) -> Path:
    """A quick structural check of a Murre checkpoint folder (no weights are loaded): it exists, is not
    empty, has a Murre ``model_index.json``, ``unet/`` and ``vae/`` with a config and complete
    safetensors weights, and a scheduler config.  Raises :class:`SceneError` naming what is wrong."""
    from murre.depth.model.loading import CheckpointError, _check_weights, read_model_index  # lazy: torch

    folder = Path(path).expanduser()
    if folder.is_dir() and not any(folder.iterdir()):
        raise SceneError(f"{folder}: model.checkpoint folder is empty (a Murre checkpoint is a diffusers "
                         f"pipeline folder: model_index.json, unet/, vae/, scheduler/)")
    try:
        read_model_index(folder)
        for part in ("unet", "vae"):
            sub = folder / part
            if not (sub / "config.json").is_file():
                raise CheckpointError(f"{sub}: no config.json")
            _check_weights(sub, ("diffusion_pytorch_model",), allow_bin_weights=False)
            for w in sorted(sub.glob("*.safetensors")):
                why = _safetensors_complete(w)
                if why:
                    raise CheckpointError(f"{w}: {why}")
        if not (folder / "scheduler" / "scheduler_config.json").is_file():
            raise CheckpointError(f"{folder / 'scheduler'}: no scheduler_config.json")
    except CheckpointError as e:
        raise SceneError(str(e)) from None
    return folder
