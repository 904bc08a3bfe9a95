"""The depth stage's options: the model group of the configs (:class:`ModelOptions`, ``configs/model/``), the
inference defaults a checkpoint stores (:class:`InferenceDefaults`) and the stage's own group
(:class:`DepthOptions`, ``configs/depth/``: the source, the processes, the size cap).

One name per knob: ``num_inference_steps``, ``ensemble_size``, ``processing_resolution``, ``alignment`` (the
pipeline's call arguments).  A checkpoint's ``model_index.json`` stores its defaults under the release's
names (``default_denoising_steps``, ...: the released checkpoint's format, which stays); :data:`CHECKPOINT_KEYS`
is the one place those names are mapped to ours (:meth:`InferenceDefaults.from_checkpoint_config` reads them,
:meth:`InferenceDefaults.checkpoint_config` writes them)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

from murre.core.errors import ConfigError
from murre.depth.align import ALIGNMENT_METHODS
from murre.depth.baseline import BaselineOptions

__all__ = ["ModelOptions", "InferenceDefaults", "DepthOptions", "resolve_source", "CHECKPOINT_KEYS", "PREDICT_KEYS",
           "DTYPES", "SCHEDULERS", "DEPTH_SOURCES", "DEFAULT_MAX_RESOLUTION"]

#: default cap on the longer side of a depth map (px): the model predicts at its processing resolution
#: (768 for the release) and upsamples, so larger maps only cost time, memory and disk
DEFAULT_MAX_RESOLUTION = 2048
DEPTH_SOURCES = ("auto", "murre", "baseline")
DTYPES = ("auto", "fp32", "float32", "fp16", "float16", "half", "bf16", "bfloat16")
SCHEDULERS = ("ddim", "lcm")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


@dataclass
class InferenceDefaults:
    """What a checkpoint runs with when a call does not say (``MurrePipeline``'s stored defaults; the
    released checkpoint's: DDIM 10 steps, 5 members, 768 px, RANSAC, method.md section 7).  Training writes
    them into the exported checkpoint (``module.inference``)."""

    num_inference_steps: int = 10
    ensemble_size: int = 5
    processing_resolution: int = 768  # longest edge (px); 0: native
    alignment: str = "ransac"  # ransac | least_squares | none

    def validate(self, where: str = "inference") -> None:
        for name in ("num_inference_steps", "ensemble_size"):
            v = getattr(self, name)
            if not (_is_int(v) and v >= 1):
                raise ConfigError(f"{where}.{name} must be an integer >= 1, got {v!r}")
        if not (_is_int(self.processing_resolution) and self.processing_resolution >= 0):
            raise ConfigError(f"{where}.processing_resolution must be an integer >= 0 (0: native), got "
                              f"{self.processing_resolution!r}")
        if self.alignment not in ALIGNMENT_METHODS:
            raise ConfigError(f"{where}.alignment must be one of {', '.join(ALIGNMENT_METHODS)}, got "
                              f"{self.alignment!r}")

    @classmethod
    def from_checkpoint_config(cls, config: Mapping) -> "InferenceDefaults":
        """The defaults stored in a pipeline config (``model_index.json``'s ``default_denoising_steps`` ...)."""
        return cls(**{ours: config[theirs] for ours, theirs in CHECKPOINT_KEYS.items() if theirs in config})

    def checkpoint_config(self, only: Mapping | None = None) -> dict:
        """These defaults under the checkpoint's names (``only``: just the keys given there, ours)."""
        keys = CHECKPOINT_KEYS if only is None else {k: CHECKPOINT_KEYS[k] for k in only}
        return {theirs: getattr(self, ours) for ours, theirs in keys.items()}


#: our name -> the name a checkpoint's model_index.json stores it under (the released checkpoint's format)
CHECKPOINT_KEYS = {"num_inference_steps": "default_denoising_steps", "ensemble_size": "default_ensemble_size",
                   "processing_resolution": "default_processing_resolution", "alignment": "default_alignment"}


@dataclass
class ModelOptions:
    """The model group (``configs/model/murre.yaml``, reconstruct's ``model.*``): the checkpoint, its
    runtime and the call arguments of ``MurrePipeline.predict_views``.  ``None``: the checkpoint's stored
    default (:class:`InferenceDefaults`)."""

    checkpoint: str | None = None  # a local Murre checkpoint folder (never downloaded)
    device: str = "auto"  # auto (cuda > mps > cpu) | cpu | cuda | cuda:N | mps
    dtype: str = "auto"  # auto: bf16 + channels-last on AMX CPUs (else fp32), bf16/fp16 on CUDA | fp32 | bf16 | fp16
    channels_last: bool | None = None  # None: auto
    scheduler: str | None = None  # None: the checkpoint's | ddim | lcm (LCM-distilled checkpoints, 1-4 steps)
    num_inference_steps: int | None = None
    ensemble_size: int | None = None
    processing_resolution: int | None = None  # longest edge; 0: native
    match_input_resolution: bool = True
    alignment: str | None = None  # ransac | least_squares | none
    batch_size: int | None = None  # (view, member) items per UNet/VAE call; None: ensemble_size
    views_per_batch: int = 4  # views predicted together by predict_scene
    seed: int = 0

    def validate(self, where: str = "model") -> None:
        """Ranges and choices (types are :func:`murre.core.schema.build_options`'s); raises ConfigError
        naming the key.  Called before any stage runs, so a typo does not surface after SfM."""
        def want(key, ok, what):
            v = getattr(self, key)
            if v is not None and not ok(v):
                raise ConfigError(f"{where}.{key} must be {what}, got {v!r}")

        want("checkpoint", lambda v: str(v) != "", "a folder path or null")
        want("dtype", lambda v: v in DTYPES, f"one of {', '.join(DTYPES)}")
        want("scheduler", lambda v: v in SCHEDULERS, "ddim, lcm or null")
        want("views_per_batch", lambda v: v >= 1, "an integer >= 1")
        want("seed", lambda v: v >= 0, "an integer >= 0")
        want("num_inference_steps", lambda v: v >= 1, "an integer >= 1 or null")
        want("ensemble_size", lambda v: v >= 1, "an integer >= 1 or null")
        want("processing_resolution", lambda v: v >= 0, "an integer >= 0 (0: native) or null")
        want("alignment", lambda v: v in ALIGNMENT_METHODS, f"one of {', '.join(ALIGNMENT_METHODS)} or null")
        want("batch_size", lambda v: v >= 1, "an integer >= 1 or null")
        if not isinstance(self.device, str) or not self.device:
            raise ConfigError(f"{where}.device must be auto, cpu, cuda, cuda:N or mps, got {self.device!r}")

    def predict_kwargs(self) -> dict:
        """The call arguments of ``predict_views`` that are set (None: the checkpoint's default)."""
        return {k: getattr(self, k) for k in PREDICT_KEYS if getattr(self, k) is not None}


#: the model group's keys that are call arguments of ``MurrePipeline.predict_views`` (the rest: runtime)
PREDICT_KEYS = ("num_inference_steps", "ensemble_size", "processing_resolution", "match_input_resolution",
                "alignment", "batch_size")


@dataclass
class DepthOptions:
    """The depth group (``configs/depth/``, reconstruct's ``depth.*``): which source gives the depth, how many
    processes share the views, the size cap, the baseline source's options."""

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


def resolve_source(depth: DepthOptions, checkpoint: str | None) -> str:
    """``murre`` or ``baseline``: ``depth.source``, where ``auto`` is murre when there is a checkpoint."""
    if depth.source == "auto":
        return "murre" if checkpoint else "baseline"
    if depth.source == "murre" and not checkpoint:
        raise ConfigError("depth.source=murre needs model.checkpoint=PATH (a local Murre checkpoint folder)")
    return depth.source
