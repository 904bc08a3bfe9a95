"""The Murre depth model: UNet construction, latent codec, empty-text embedding, loading, runtime.

Import-light: submodules import torch/diffusers; ``murre.depth.model`` re-exports their public names lazily.
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    "InputLayout": "unet", "input_layout": "unet", "expand_conv_in": "unet", "build_unet_from_sd": "loading",
    "check_unet": "unet", "unet_downsampling_factor": "unet",
    "vae_scale_factor": "codec", "encode_image": "codec", "encode_depth": "codec", "decode_depth": "codec",
    "encode_empty_prompt": "text", "save_empty_embedding": "text", "load_empty_embedding": "text",
    "CheckpointError": "loading", "load_murre_parts": "loading", "load_stable_diffusion_parts": "loading",
    "cpu_has_amx_bf16": "runtime", "resolve_device": "runtime", "resolve_dtype": "runtime",
    "sd2_unet_config": "configs", "sd_vae_config": "configs", "ddim_scheduler_config": "configs",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"murre.depth.model.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'murre.depth.model' has no attribute {name!r}")
