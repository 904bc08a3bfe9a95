"""MurrePipeline: SfM-guided diffusion depth for one or many views.

Per view (method.md sections 4, 5, 7)::

    image, sparse depth (0 = no point, or ViewPoints)
      -> resize to the processing resolution (longest edge; 0 = native); the sparse points are
         re-rasterised there (nearest point wins a pixel, depth values never interpolated)
      -> build_conditioning (normalise, KNN-densify, distance map)
      -> replicate-pad image, dense map and distance map to a multiple of vae_factor * unet_factor
      -> VAE-encode image and dense map ONCE per view; distance map -> latent size (nearest)
      -> DDIM / LCM denoising of the ensemble members, batched (also across views of equal size)
      -> VAE-decode, unpad, pixel-wise median over members (uncertainty: median absolute deviation)
      -> resize to the input resolution, de-normalise with the view's (d_min, d_max)
      -> align (RANSAC / least squares / none) to the raw sparse depth at the output resolution.

Loading is offline and safe (see :mod:`murre.depth.model.loading`); the empty-prompt embedding is stored with
the pipeline so inference needs no text encoder.
"""
from __future__ import annotations

import inspect
import logging
import math
import numbers
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from diffusers import DiffusionPipeline
from diffusers.utils import BaseOutput
from tqdm.auto import tqdm

from murre.depth.align import ALIGNMENT_METHODS, Alignment, align_depth
from murre.depth.conditioning import DEFAULT_KNN_K, RELEASE, Conditioning, Normalization, build_conditioning
from murre.depth.model.codec import decode_depth, encode_depth, encode_image, vae_scale_factor
from murre.depth.model.loading import build_unet_from_sd, load_murre_parts, load_stable_diffusion_parts
from murre.depth.model.runtime import runtime_plan
from murre.depth.model.text import encode_empty_prompt, save_empty_embedding
from murre.depth.model.unet import check_unet, unet_downsampling_factor
from murre.depth.options import InferenceDefaults
from murre.depth.sparse import ViewPoints, rasterize

__all__ = ["MurrePipeline", "MurrePipelineOutput", "ensemble_median", "processing_size", "pad_to_multiple",
           "unpad", "sparse_map_to_points", "image_to_tensor"]

log = logging.getLogger(__name__)

ImageInput = Any  # PIL.Image.Image | np.ndarray (H, W, 3) | torch.Tensor (3, H, W) / (1, 3, H, W)


@dataclass
class MurrePipelineOutput(BaseOutput):
    """Prediction for one view.

    ``depth``: (H, W) float32 metric depth in SfM units (de-normalised and aligned), at the input
    resolution (processing resolution when ``match_input_resolution=False``).
    ``depth_normalized``: (H, W) float32 in [0, 1], the ensembled prediction before de-normalisation.
    ``uncertainty``: (H, W) float32 median absolute deviation of the members, in the same units as
    ``depth`` (normalised MAD x (d_max - d_min) x |alignment scale|); ``None`` when ``ensemble_size == 1``.
    ``latents``: (ensemble_size, L, h, w) float32 final denoised latents on the padded latent grid.
    ``alignment``: the fit ``depth = scale * de-normalised prediction + shift``.
    ``normalization``: the view's (d_min, d_max) from its sparse depth.
    ``timings``: seconds for prepare (resize + conditioning) / encode / denoise / decode / align / total
    (encode/denoise/decode: the view's share when views are batched).
    """

    depth: np.ndarray
    depth_normalized: np.ndarray
    uncertainty: np.ndarray | None
    latents: torch.Tensor
    alignment: Alignment
    normalization: Normalization
    timings: dict


def processing_size(height: int, width: int, processing_resolution: int) -> tuple[int, int]:
    """(h, w) with the longest edge at ``processing_resolution`` (aspect kept); 0 = native size."""
    if processing_resolution == 0:
        return height, width
    scale = processing_resolution / max(height, width)
    return max(1, round(height * scale)), max(1, round(width * scale))


def pad_to_multiple(x: torch.Tensor, multiple: int) -> torch.Tensor:
    """Replicate-pad a (B, C, H, W) tensor on the bottom and right to multiples of ``multiple``."""
    ph, pw = (-x.shape[-2]) % multiple, (-x.shape[-1]) % multiple
    if ph == 0 and pw == 0:
        return x
    return F.pad(x, (0, pw, 0, ph), mode="replicate")


def unpad(x: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Inverse of :func:`pad_to_multiple` (drops exactly the padding)."""
    return x[..., :height, :width]


def _median(x: torch.Tensor) -> torch.Tensor:
    """Median over dim 0; the mean of the two middle values for an even count (numpy's convention).

    The release takes ``torch.median``, the lower of the two middle values, for an even ensemble; odd
    ensembles (the default 5) agree exactly.  The average is kept: it is symmetric, where the lower middle
    leans an even ensemble towards nearer depth.
    """
    n = x.shape[0]
    s = x.sort(dim=0).values
    return s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])


def ensemble_median(preds: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(E, H, W) member predictions -> (pixel-wise median, median absolute deviation or None if E == 1)."""
    if preds.dim() != 3 or preds.shape[0] < 1:
        raise ValueError(f"preds must be (E, H, W) with E >= 1, got {tuple(preds.shape)}")
    if preds.shape[0] == 1:
        return preds[0], None
    med = _median(preds)
    return med, _median((preds - med).abs())


def sparse_map_to_points(sparse_depth: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, v, z) of the nonzero pixels of an (H, W) sparse map, at pixel centres (col + 0.5, row + 0.5)."""
    rows, cols = np.nonzero(sparse_depth > 0)
    return cols + 0.5, rows + 0.5, sparse_depth[rows, cols].astype(np.float32)


def image_to_tensor(image: ImageInput) -> torch.Tensor:
    """(3, H, W) float32 CPU tensor in [0, 1]; raises ``ValueError`` for anything else than an RGB image."""
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - PIL ships with diffusers
        Image = None
    if Image is not None and isinstance(image, Image.Image):
        image = np.asarray(image.convert("RGB"))
    if isinstance(image, np.ndarray):
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"image array must be (H, W, 3), got shape {image.shape}")
        arr = np.ascontiguousarray(image)
        t = torch.from_numpy(arr if arr.flags.writeable else arr.copy()).permute(2, 0, 1)
    elif isinstance(image, torch.Tensor):
        t = image.detach()
        if t.dim() == 4 and t.shape[0] == 1:
            t = t[0]
        if t.dim() != 3 or t.shape[0] != 3:
            raise ValueError(f"image tensor must be (3, H, W) or (1, 3, H, W), got shape {tuple(image.shape)}")
        t = t.cpu()
    else:
        raise ValueError(f"image must be a PIL image, an (H, W, 3) array or a (3, H, W) tensor, "
                         f"got {type(image).__name__}")
    if t.dtype == torch.uint8:
        return t.float() / 255.0
    if not t.is_floating_point():
        raise ValueError(f"image must be uint8 or float in [0, 1], got dtype {t.dtype}")
    t = t.float()
    if not torch.isfinite(t).all() or t.min() < 0.0 or t.max() > 1.0:
        raise ValueError("float image values must be finite and in [0, 1] (uint8 images are divided by 255)")
    return t


def _resize(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize of (B, C, H, W), antialiased when shrinking."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    shrink = size[0] < x.shape[-2] or size[1] < x.shape[-1]
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=shrink)


@dataclass
class _View:
    """One view prepared for the model (CPU tensors at the padded processing size)."""

    index: int
    input_size: tuple[int, int]  # (H, W)
    proc_size: tuple[int, int]  # (h, w)
    image: torch.Tensor  # (1, 3, hp, wp) in [-1, 1]
    dense: torch.Tensor  # (1, 1, hp, wp) in [0, 1]
    distance: torch.Tensor  # (1, 1, hp, wp)
    cond: Conditioning
    target: np.ndarray  # raw sparse depth at the output resolution
    target_valid: np.ndarray
    generator: torch.Generator | None
    latents: torch.Tensor | None
    prepare_time: float = 0.0  # seconds spent resizing, rasterising and building the conditioning


class _Clock:
    """Wall-clock sections, synchronising CUDA so GPU time lands in the right section."""

    def __init__(self, device: torch.device):
        self.device = device
        self.times: dict[str, float] = defaultdict(float)
        self._t = self._now()

    def _now(self) -> float:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        elif self.device.type == "mps":
            torch.mps.synchronize()
        return time.perf_counter()

    def lap(self, name: str) -> None:
        t = self._now()
        self.times[name] += t - self._t
        self._t = t


class MurrePipeline(DiffusionPipeline):
    """SfM-guided monocular depth (Murre): SD2 UNet with a 13-channel input, frozen VAE, DDIM/LCM.

    Build with :meth:`from_pretrained` (a Murre checkpoint folder), :meth:`from_stable_diffusion` (a
    trainable model from Stable Diffusion v2) or the constructor.  Pipeline defaults are stored in the
    checkpoint's ``model_index.json`` under the release's names (``default_denoising_steps``, ...; the
    constructor's arguments); :meth:`inference_defaults` gives them under the call arguments' names.
    """

    _optional_components = ["text_encoder", "tokenizer"]
    model_cpu_offload_seq = "unet->vae"

    def __init__(
        self,
        unet,
        vae,
        scheduler,
        text_encoder=None,
        tokenizer=None,
        empty_text_embedding: torch.Tensor | None = None,
        default_denoising_steps: int = InferenceDefaults.num_inference_steps,
        default_ensemble_size: int = InferenceDefaults.ensemble_size,
        default_processing_resolution: int = InferenceDefaults.processing_resolution,
        default_alignment: str = InferenceDefaults.alignment,
        knn_k: int = DEFAULT_KNN_K,
        use_distance: bool = RELEASE.use_distance,
        keep_near_outliers: bool = RELEASE.keep_near_outliers,
    ):
        super().__init__()
        self.layout = check_unet(unet, int(vae.config.latent_channels))
        if default_alignment not in ALIGNMENT_METHODS:
            raise ValueError(f"default_alignment must be one of {ALIGNMENT_METHODS}, got {default_alignment!r}")
        self.register_modules(unet=unet, vae=vae, scheduler=scheduler, text_encoder=text_encoder,
                              tokenizer=tokenizer)
        self.register_to_config(
            default_denoising_steps=int(default_denoising_steps),
            default_ensemble_size=int(default_ensemble_size),
            default_processing_resolution=int(default_processing_resolution),
            default_alignment=default_alignment,
            knn_k=int(knn_k),
            use_distance=bool(use_distance),
            keep_near_outliers=bool(keep_near_outliers),
        )
        if empty_text_embedding is None:
            if text_encoder is None or tokenizer is None:
                raise ValueError("MurrePipeline needs empty_text_embedding, or a text_encoder and tokenizer "
                                 "to compute it")
            empty_text_embedding = encode_empty_prompt(tokenizer, text_encoder)
        cross = int(unet.config.cross_attention_dim)
        if empty_text_embedding.dim() != 3 or empty_text_embedding.shape[-1] != cross:
            raise ValueError(f"empty_text_embedding must be (1, tokens, {cross}) for this UNet, "
                             f"got {tuple(empty_text_embedding.shape)}")
        self.empty_text_embedding = empty_text_embedding.detach().float().cpu()

    # ------------------------------------------------------------------ construction / IO
    @classmethod
    def from_pretrained(cls, pretrained_model_name_or_path: str | Path, device: str | torch.device | None = None,
                        dtype: str | torch.dtype | None = "auto", channels_last: bool | None = None,
                        torch_dtype: torch.dtype | None = None, keep_text_encoder: bool = False,
                        allow_bin_weights: bool = False, **config) -> "MurrePipeline":
        """Load a Murre checkpoint from a local folder (never the network).

        Accepts the authors' released layout (text_encoder/ + tokenizer/; the empty embedding is computed
        once and the text encoder dropped unless ``keep_text_encoder``) and :meth:`save_pretrained`
        output.  ``device``/``dtype``/``channels_last``: see :meth:`set_runtime` (``torch_dtype`` is an
        alias of ``dtype``).  ``config`` overrides stored pipeline defaults (e.g. ``default_ensemble_size``).
        Raises :class:`murre.depth.model.loading.CheckpointError` naming what is wrong.
        """

        parts = load_murre_parts(pretrained_model_name_or_path, with_text_encoder=True if keep_text_encoder else None,
                                 allow_bin_weights=allow_bin_weights)
        known = cls._config_keys()
        stored = {k: v for k, v in parts.config.items() if k in known}
        ignored = sorted(set(parts.config) - known)
        if ignored:
            log.info("model_index.json: ignoring unknown settings %s", ignored)
        embedding = parts.empty_text_embedding
        if embedding is None:
            embedding = encode_empty_prompt(parts.tokenizer, parts.text_encoder)
        text_encoder, tokenizer = (parts.text_encoder, parts.tokenizer) if keep_text_encoder else (None, None)
        pipe = cls(unet=parts.unet, vae=parts.vae, scheduler=parts.scheduler, text_encoder=text_encoder,
                   tokenizer=tokenizer, empty_text_embedding=embedding, **{**stored, **config})
        return pipe.set_runtime(device, torch_dtype if torch_dtype is not None else dtype, channels_last)

    @classmethod
    def from_stable_diffusion(cls, path: str | Path, scheduler_config: dict | None = None,
                              keep_text_encoder: bool = False, allow_bin_weights: bool = False,
                              **config) -> "MurrePipeline":
        """A trainable float32 CPU pipeline initialised from a Stable Diffusion v2 folder.

        ``conv_in`` is widened 4 -> 13 by :func:`murre.depth.model.expand_conv_in` (everything else unchanged),
        the scheduler becomes a DDIM scheduler with SD's config (``scheduler_config`` overrides entries,
        e.g. ``{"timestep_spacing": "trailing"}``), and the empty-prompt embedding is computed once.
        """
        from diffusers import DDIMScheduler

        parts = load_stable_diffusion_parts(path, allow_bin_weights=allow_bin_weights)
        embedding = encode_empty_prompt(parts.tokenizer, parts.text_encoder)
        scheduler = DDIMScheduler.from_config(parts.scheduler.config, **(scheduler_config or {}))
        text_encoder, tokenizer = (parts.text_encoder, parts.tokenizer) if keep_text_encoder else (None, None)
        return cls(unet=build_unet_from_sd(parts.unet), vae=parts.vae, scheduler=scheduler,
                   text_encoder=text_encoder, tokenizer=tokenizer, empty_text_embedding=embedding, **config)

    @classmethod
    def _config_keys(cls) -> set[str]:
        params = inspect.signature(cls.__init__).parameters
        return {k for k in params if k not in ("self", "unet", "vae", "scheduler", "text_encoder", "tokenizer",
                                               "empty_text_embedding")}

    def save_pretrained(self, save_directory: str | Path, safe_serialization: bool = True, **kwargs) -> None:
        """Write a folder that :meth:`from_pretrained` loads: diffusers layout + the empty embedding.

        Only safetensors are written; text_encoder/tokenizer are included only when kept on the pipeline.
        """
        if not safe_serialization:
            raise ValueError("MurrePipeline only saves safetensors (safe_serialization=True)")
        if kwargs.get("push_to_hub"):
            raise ValueError("push_to_hub is not supported: checkpoints are saved to local folders only")
        super().save_pretrained(save_directory, safe_serialization=True, **kwargs)
        save_empty_embedding(self.empty_text_embedding, save_directory)

    def set_runtime(self, device: str | torch.device | None = None, dtype: str | torch.dtype | None = "auto",
                    channels_last: bool | None = None, compile: bool | None = None,
                    decode_batch_size: int | None = None) -> "MurrePipeline":
        """Move/cast UNet and VAE (and a kept text encoder) and choose how they run.

        ``device``: None/"auto" = CUDA > MPS > CPU.  ``dtype``: "auto" = bf16 on CPUs with AMX-BF16 (else
        fp32), bf16/fp16 on CUDA, fp16 on MPS; or "fp32"/"fp16"/"bf16"/a torch dtype.  ``channels_last``,
        ``compile`` (``torch.compile`` of the UNet and the VAE) and ``decode_batch_size`` (members per
        decoder call): None = chosen per device and CPU kind by :func:`murre.depth.model.runtime.runtime_plan`.
        """

        plan = runtime_plan(device, dtype, channels_last, compile, decode_batch_size)
        for module, cl in ((self.unet, plan.channels_last), (self.vae, plan.vae_memory_format_channels_last)):
            fmt = torch.channels_last if cl else torch.contiguous_format
            if getattr(module, "_keep_in_fp32_modules", None):
                module.to(device=plan.device, dtype=plan.dtype)
            else:  # plain cast: diffusers' ModelMixin.to warns spuriously about an empty fp32-module list
                torch.nn.Module.to(module, device=plan.device, dtype=plan.dtype)
            torch.nn.Module.to(module, memory_format=fmt)
        for module in (self.unet, self.vae.encoder, self.vae.decoder):
            if plan.compile:
                module.compile(dynamic=False)  # in place: state_dict and save_pretrained unchanged
            else:
                module._compiled_call_impl = None
        if self.text_encoder is not None:
            self.text_encoder.to(device=plan.device)
        self.runtime_plan = plan
        return self

    def set_scheduler(self, name: str) -> "MurrePipeline":
        """Switch between ``"ddim"`` and ``"lcm"`` (1-4 steps, for LCM-distilled UNets), keeping the
        noise-schedule config (including ``timestep_spacing``)."""
        from diffusers import DDIMScheduler, LCMScheduler

        classes = {"ddim": DDIMScheduler, "lcm": LCMScheduler}
        if name not in classes:
            raise ValueError(f"scheduler must be one of {sorted(classes)}, got {name!r}")
        self.scheduler = classes[name].from_config(self.scheduler.config)
        return self

    # ------------------------------------------------------------------ geometry helpers
    @property
    def latent_factor(self) -> int:
        """Pixels per latent cell (VAE down-sampling)."""
        return vae_scale_factor(self.vae)

    @property
    def pad_multiple(self) -> int:
        """Input sizes are padded to multiples of this: VAE factor x UNet factor (64 for SD2)."""
        return self.latent_factor * unet_downsampling_factor(self.unet)

    def inference_defaults(self) -> InferenceDefaults:
        """The stored defaults (steps, members, processing resolution, alignment) under the call arguments'
        names (:data:`murre.depth.options.CHECKPOINT_KEYS`)."""
        return InferenceDefaults.from_checkpoint_config(self.config)

    def latent_shape(self, height: int, width: int, ensemble_size: int | None = None,
                     processing_resolution: int | None = None) -> tuple[int, int, int, int]:
        """Shape of the ``latents`` argument for an input of (height, width)."""
        d = self.inference_defaults()
        e = d.ensemble_size if ensemble_size is None else ensemble_size
        res = d.processing_resolution if processing_resolution is None else processing_resolution
        h, w = processing_size(height, width, res)
        m, f = self.pad_multiple, self.latent_factor
        return (e, self.layout.latent_channels, math.ceil(h / m) * m // f, math.ceil(w / m) * m // f)

    def memory_estimate(self, sizes: Sequence[tuple[int, int]], ensemble_size: int | None = None,
                        batch_size: int | None = None, processing_resolution: int | None = None,
                        **_) -> dict[str, int]:
        """A lower bound of the bytes :meth:`predict_views` allocates for views of ``sizes`` ((width, height)
        each) predicted together: ``members`` (every member's decoded depth, noise and final latents, kept
        for the median) and ``batch`` (one VAE decode call: ``batch_size`` items at full processing
        resolution through the decoder's widest layer).  Nothing is allocated."""
        d = self.inference_defaults()
        E = d.ensemble_size if ensemble_size is None else int(ensemble_size)
        bs = E if batch_size is None else int(batch_size)
        dbs = getattr(getattr(self, "runtime_plan", None), "decode_batch_size", None) or bs
        res = d.processing_resolution if processing_resolution is None else processing_resolution
        L = self.layout.latent_channels
        m, f = self.pad_multiple, self.latent_factor
        members = widest = 0
        for w, h in sizes:
            hp, wp = (math.ceil(x / m) * m for x in processing_size(int(h), int(w), res))
            members += E * (hp * wp + 2 * L * (hp // f) * (wp // f)) * 4
            widest = max(widest, hp * wp)
        ch = max(int(c) for c in (getattr(self.vae.config, "block_out_channels", None) or [1]))
        return {"members": int(members + 3 * E * widest * 4),  # + the median's copies of one view's members
                "batch": int(min(dbs, E * len(sizes)) * widest * ch * 4 * 2)}

    def _runtime(self) -> tuple[torch.device, torch.dtype, bool]:
        p = self.unet.conv_in.weight
        return p.device, p.dtype, p.is_contiguous(memory_format=torch.channels_last) and not p.is_contiguous()

    # ------------------------------------------------------------------ inputs
    def _conditioning(self, knn_k: int | None, use_distance: bool | None, keep_near_outliers: bool | None) -> dict:
        """build_conditioning's knobs: the call's, else the checkpoint config's.  Raises ``ValueError``."""
        if knn_k is not None and (isinstance(knn_k, bool) or not isinstance(knn_k, (int, np.integer)) or knn_k < 0):
            raise ValueError(f"knn_k must be an integer >= 0, got {knn_k!r}")
        for name, v in (("use_distance", use_distance), ("keep_near_outliers", keep_near_outliers)):
            if v is not None and not isinstance(v, bool):
                raise ValueError(f"{name} must be a bool or None, got {v!r}")
        return {"knn_k": int(self.config.knn_k if knn_k is None else knn_k),
                "use_distance": bool(self.config.use_distance if use_distance is None else use_distance),
                "keep_near_outliers": bool(self.config.keep_near_outliers if keep_near_outliers is None
                                           else keep_near_outliers)}

    def check_inputs(self, image: ImageInput, sparse_depth, num_inference_steps: int, ensemble_size: int,
                     processing_resolution: int, match_input_resolution: bool, max_depth: float | None,
                     alignment: str, batch_size: int, generator, latents) -> tuple[int, int]:
        """Validate one view's inputs and the settings; returns the image's (H, W).  Raises ``ValueError``."""
        def _pos_int(name, v, minimum=1):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < minimum:
                raise ValueError(f"{name} must be an integer >= {minimum}, got {v!r}")

        _pos_int("num_inference_steps", num_inference_steps)
        _pos_int("ensemble_size", ensemble_size)
        _pos_int("processing_resolution", processing_resolution, 0)
        _pos_int("batch_size", batch_size)
        if not isinstance(match_input_resolution, bool):
            raise ValueError(f"match_input_resolution must be a bool, got {match_input_resolution!r}")
        if alignment not in ALIGNMENT_METHODS:
            raise ValueError(f"alignment must be one of {ALIGNMENT_METHODS}, got {alignment!r}")
        if max_depth is not None and not (isinstance(max_depth, numbers.Real) and not isinstance(max_depth, bool)
                                          and math.isfinite(max_depth) and max_depth > 0):
            raise ValueError(f"max_depth must be a positive number or None, got {max_depth!r}")
        if generator is not None and not isinstance(generator, torch.Generator):
            raise ValueError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
        img = image_to_tensor(image)
        H, W = int(img.shape[1]), int(img.shape[2])
        if isinstance(sparse_depth, ViewPoints):
            if (sparse_depth.width, sparse_depth.height) != (W, H):
                raise ValueError(f"ViewPoints {sparse_depth.name!r} are for a {sparse_depth.width}x"
                                 f"{sparse_depth.height} image, but the image is {W}x{H}")
        elif isinstance(sparse_depth, np.ndarray):
            if sparse_depth.shape != (H, W):
                raise ValueError(f"sparse_depth must be (H, W) = {(H, W)} like the image, got {sparse_depth.shape}")
            if not np.issubdtype(sparse_depth.dtype, np.number):
                raise ValueError(f"sparse_depth must be numeric, got dtype {sparse_depth.dtype}")
            if not np.isfinite(sparse_depth).all():
                raise ValueError("sparse_depth has non-finite values; use 0 for pixels without a point")
            if (sparse_depth < 0).any():
                raise ValueError("sparse_depth has negative values; depths must be > 0 (0 = no point)")
        else:
            raise ValueError(f"sparse_depth must be an (H, W) numpy array or ViewPoints, "
                             f"got {type(sparse_depth).__name__}")
        if latents is not None:
            want = self.latent_shape(H, W, ensemble_size, processing_resolution)
            if not isinstance(latents, torch.Tensor) or tuple(latents.shape) != want:
                got = tuple(latents.shape) if isinstance(latents, torch.Tensor) else type(latents).__name__
                raise ValueError(f"latents must be a tensor of shape {want} (ensemble, channels, h, w), got {got}")
        return H, W

    def _prepare_view(self, index: int, image: ImageInput, sparse_depth, processing_resolution: int,
                      match_input_resolution: bool, max_depth: float | None, generator, latents,
                      conditioning: dict | None = None) -> _View:
        t0 = time.perf_counter()
        img = image_to_tensor(image)[None]
        H, W = img.shape[-2:]
        h, w = processing_size(H, W, processing_resolution)
        img = _resize(img, (h, w))
        if isinstance(sparse_depth, ViewPoints):
            sp, sp_valid = sparse_depth.rasterize(w, h)
            raw = sparse_depth.rasterize(W, H) if match_input_resolution else (sp, sp_valid)
        else:
            raw_map = np.asarray(sparse_depth, dtype=np.float32)
            if (h, w) == (H, W):
                sp, sp_valid = raw_map, raw_map > 0
            else:
                sp, sp_valid = rasterize(*sparse_map_to_points(raw_map), W, H, w, h)
            raw = (raw_map, raw_map > 0) if match_input_resolution else (sp, sp_valid)
        cond = build_conditioning(sp, sp_valid, max_depth=max_depth,
                                  **(conditioning or self._conditioning(None, None, None)))
        target, target_valid = raw
        if max_depth is not None:  # depths clipped away by the conditioning cannot be predicted
            target_valid = target_valid & (target <= max_depth)
        m = self.pad_multiple
        pad = lambda a: pad_to_multiple(a, m)  # noqa: E731
        return _View(
            index=index, input_size=(H, W), proc_size=(h, w),
            image=pad(img * 2.0 - 1.0),
            dense=pad(torch.from_numpy(cond.dense)[None, None]),
            distance=pad(torch.from_numpy(cond.distance)[None, None]),
            cond=cond, target=target, target_valid=target_valid, generator=generator, latents=latents,
            prepare_time=time.perf_counter() - t0,
        )

    # ------------------------------------------------------------------ model steps
    def _chunks(self, n: int, batch_size: int):
        for s in range(0, n, batch_size):
            yield slice(s, min(n, s + batch_size))

    def encode_conditions(self, images: torch.Tensor, dense: torch.Tensor, distance: torch.Tensor,
                          batch_size: int) -> torch.Tensor:
        """(V, 3, H, W) images in [-1, 1], (V, 1, H, W) dense maps in [0, 1] and distance maps ->
        (V, 2L + 1, H/f, W/f) float32 condition latents: image | dense | distance (nearest)."""
        img_lat = torch.cat([encode_image(self.vae, images[s]) for s in self._chunks(len(images), batch_size)])
        den_lat = torch.cat([encode_depth(self.vae, dense[s]) for s in self._chunks(len(dense), batch_size)])
        dist = F.interpolate(distance.float(), size=img_lat.shape[-2:], mode="nearest").to(img_lat.device)
        return torch.cat([img_lat, den_lat, dist], dim=1)

    def denoise(self, cond: torch.Tensor, noise: torch.Tensor, num_inference_steps: int,
                generators: list[torch.Generator | None] | None = None, progress=None) -> torch.Tensor:
        """Run the scheduler loop on one batch: cond (B, 2L+1, h, w), noise (B, L, h, w) -> latents (float32)."""
        device, dtype, cl = self._runtime()
        fmt = torch.channels_last if cl else torch.contiguous_format
        B = cond.shape[0]
        emb = self.empty_text_embedding.to(device=device, dtype=dtype).expand(B, -1, -1)
        gen = None
        if generators is not None and any(g is not None for g in generators):
            gen = generators if all(g is not None for g in generators) else None
        self.scheduler.set_timesteps(num_inference_steps, device=device)
        latents = noise.to(device=device, dtype=torch.float32) * self.scheduler.init_noise_sigma
        cond = cond.to(device=device, dtype=dtype)
        for t in self.scheduler.timesteps:
            x = torch.cat([cond, self.scheduler.scale_model_input(latents, t).to(dtype)], dim=1)
            pred = self.unet(x.contiguous(memory_format=fmt), t, encoder_hidden_states=emb).sample
            latents = self.scheduler.step(pred.float(), t, latents, generator=gen).prev_sample
            if progress is not None:
                progress.update(1)
        return latents

    def _noise(self, view: _View, shape: tuple[int, ...]) -> torch.Tensor:
        if view.latents is not None:
            return view.latents.detach().float().cpu()
        g = view.generator
        return torch.randn(shape, generator=g, device=g.device if g is not None else "cpu", dtype=torch.float32).cpu()

    def _run_group(self, views: list[_View], num_inference_steps: int, ensemble_size: int, batch_size: int,
                   show_progress_bar: bool) -> list[tuple[torch.Tensor, torch.Tensor, dict]]:
        """Encode once per view, denoise all (view, member) items in batches, decode; per view
        returns (member predictions (E, h, w) CPU, final latents (E, L, hl, wl) CPU, timings)."""
        device, _, _ = self._runtime()
        clock = _Clock(device)
        V, E = len(views), ensemble_size
        cond = self.encode_conditions(torch.cat([v.image for v in views]), torch.cat([v.dense for v in views]),
                                      torch.cat([v.distance for v in views]), batch_size)
        clock.lap("encode")
        shape = (E, self.layout.latent_channels, *cond.shape[-2:])
        noise = torch.cat([self._noise(v, shape) for v in views])  # (V*E, L, hl, wl)
        owner = torch.arange(V).repeat_interleave(E)
        gens = [views[int(i)].generator for i in owner]
        chunks = list(self._chunks(V * E, batch_size))
        disable = not show_progress_bar or getattr(self, "_progress_bar_config", {}).get("disable", False)
        bar = tqdm(total=len(chunks) * num_inference_steps, desc="denoising", leave=False, disable=disable)
        latents = torch.cat([self.denoise(cond[owner[s].to(cond.device)], noise[s], num_inference_steps,
                                          gens[s], bar) for s in chunks])
        bar.close()
        clock.lap("denoise")
        dbs = getattr(getattr(self, "runtime_plan", None), "decode_batch_size", None) or batch_size
        depth = torch.cat([decode_depth(self.vae, latents[s])
                           for s in self._chunks(V * E, dbs)])[:, 0].cpu()  # (V*E, hp, wp)
        clock.lap("decode")
        times = {k: v / V for k, v in clock.times.items()}
        times["total"] = sum(times.values())
        out = []
        for i, v in enumerate(views):
            h, w = v.proc_size
            out.append((unpad(depth[i * E:(i + 1) * E], h, w), latents[i * E:(i + 1) * E].cpu(), dict(times)))
        return out

    def _finish(self, view: _View, preds: torch.Tensor, latents: torch.Tensor, timings: dict,
                match_input_resolution: bool, alignment: str) -> MurrePipelineOutput:
        t0 = time.perf_counter()
        med, mad = ensemble_median(preds)
        size = view.input_size if match_input_resolution else view.proc_size
        med = _resize(med[None, None], size)[0, 0].clamp(0.0, 1.0)
        if mad is not None:
            mad = _resize(mad[None, None], size)[0, 0].clamp_min(0.0)
        norm = view.cond.normalization
        n = med.numpy().astype(np.float32)
        depth, fit = align_depth(norm.denormalize(n), view.target, view.target_valid, method=alignment)
        unc = None if mad is None else (mad.numpy() * (norm.range * abs(fit.scale))).astype(np.float32)
        timings = {"prepare": view.prepare_time, **timings}
        timings["align"] = time.perf_counter() - t0
        timings["total"] = timings.get("total", 0.0) + view.prepare_time + timings["align"]
        return MurrePipelineOutput(depth=depth, depth_normalized=n, uncertainty=unc, latents=latents,
                                   alignment=fit, normalization=norm, timings=timings)

    # ------------------------------------------------------------------ public inference
    @torch.inference_mode()
    def predict_views(
        self,
        images: Sequence[ImageInput],
        sparse_depths: Sequence,
        num_inference_steps: int | None = None,
        ensemble_size: int | None = None,
        processing_resolution: int | None = None,
        match_input_resolution: bool = True,
        max_depth: float | None = None,
        alignment: str | None = None,
        batch_size: int | None = None,
        generator: torch.Generator | Sequence[torch.Generator | None] | None = None,
        latents: Sequence[torch.Tensor | None] | None = None,
        show_progress_bar: bool = True,
        knn_k: int | None = None,
        use_distance: bool | None = None,
        keep_near_outliers: bool | None = None,
    ) -> list[MurrePipelineOutput]:
        """Predict several views; views with the same padded processing size share UNet/VAE batches.

        ``generator``: one generator (its stream is consumed view after view) or one per view (each
        view's result then depends only on its own generator).  ``latents``: per view, the initial noise
        of shape :meth:`latent_shape` (``None`` entries draw from the generator).  ``batch_size``: items
        (view, member) per UNet/VAE call; default ``ensemble_size``.  See :meth:`__call__` for the rest.
        """
        conditioning = self._conditioning(knn_k, use_distance, keep_near_outliers)
        d = self.inference_defaults()
        steps = d.num_inference_steps if num_inference_steps is None else num_inference_steps
        E = d.ensemble_size if ensemble_size is None else ensemble_size
        res = d.processing_resolution if processing_resolution is None else processing_resolution
        align = d.alignment if alignment is None else alignment
        bs = E if batch_size is None else batch_size
        images, sparse_depths = list(images), list(sparse_depths)
        if len(images) != len(sparse_depths):
            raise ValueError(f"got {len(images)} images but {len(sparse_depths)} sparse depths")
        if isinstance(generator, torch.Generator) or generator is None:
            gens = [generator] * len(images)
        elif isinstance(generator, (list, tuple)):
            gens = list(generator)
            if len(gens) != len(images):
                raise ValueError(f"got {len(gens)} generators for {len(images)} views")
        else:
            raise ValueError(f"generator must be a torch.Generator, a list of them (one per view) or None, "
                             f"got {type(generator).__name__}")
        lats = [None] * len(images) if latents is None else list(latents)
        if len(lats) != len(images):
            raise ValueError(f"got {len(lats)} latents for {len(images)} views")
        for img, sp, g, lat in zip(images, sparse_depths, gens, lats):
            self.check_inputs(img, sp, steps, E, res, match_input_resolution, max_depth, align, bs, g, lat)

        views = [self._prepare_view(i, img, sp, res, match_input_resolution, max_depth, g, lat, conditioning)
                 for i, (img, sp, g, lat) in enumerate(zip(images, sparse_depths, gens, lats))]
        groups: dict[tuple[int, int], list[_View]] = defaultdict(list)
        for v in views:
            groups[tuple(v.image.shape[-2:])].append(v)
        results: list[MurrePipelineOutput | None] = [None] * len(views)
        for group in groups.values():
            for v, (preds, lat, times) in zip(group, self._run_group(group, steps, E, bs, show_progress_bar)):
                results[v.index] = self._finish(v, preds, lat, times, match_input_resolution, align)
        return results  # type: ignore[return-value]

    def __call__(
        self,
        image: ImageInput,
        sparse_depth,
        num_inference_steps: int | None = None,
        ensemble_size: int | None = None,
        processing_resolution: int | None = None,
        match_input_resolution: bool = True,
        max_depth: float | None = None,
        alignment: str | None = None,
        batch_size: int | None = None,
        generator: torch.Generator | None = None,
        latents: torch.Tensor | None = None,
        show_progress_bar: bool = True,
        knn_k: int | None = None,
        use_distance: bool | None = None,
        keep_near_outliers: bool | None = None,
    ) -> MurrePipelineOutput:
        """Depth of one view.

        ``image``: PIL image, (H, W, 3) uint8 array (or float in [0, 1]) or (3, H, W) tensor.
        ``sparse_depth``: (H, W) float array at the image resolution, 0 = no point, or ``ViewPoints``.
        ``num_inference_steps`` / ``ensemble_size`` / ``processing_resolution`` (longest edge, 0 = native)
        / ``alignment`` ("ransac", "least_squares", "none"): default from the checkpoint config.
        ``match_input_resolution``: output at the input size (else at the processing size).
        ``max_depth``: clip the sparse depth before normalisation (points beyond are left out of the
        alignment).  ``batch_size``: members per UNet/VAE call (default: the whole ensemble).
        ``generator`` / ``latents``: initial noise (``latents`` shape: :meth:`latent_shape`).
        ``knn_k`` / ``use_distance`` / ``keep_near_outliers``: the conditioning, default from the checkpoint
        config (an override is a call argument: the loaded config is left as it is).
        """
        return self.predict_views(
            [image], [sparse_depth], num_inference_steps=num_inference_steps, ensemble_size=ensemble_size,
            processing_resolution=processing_resolution, match_input_resolution=match_input_resolution,
            max_depth=max_depth, alignment=alignment, batch_size=batch_size, generator=generator,
            latents=None if latents is None else [latents], show_progress_bar=show_progress_bar, knn_k=knn_k,
            use_distance=use_distance, keep_near_outliers=keep_near_outliers)[0]
