"""What a training run starts from: UNet (trainable), VAE (frozen), empty-text embedding, noise schedule.

Builders (each a Hydra ``_target_`` in ``configs/train_model/``):

* :func:`from_stable_diffusion` -- the paper: SD2 weights, ``conv_in`` widened 4 -> 13
  (:func:`murre.depth.model.expand_conv_in` via :meth:`MurrePipeline.from_stable_diffusion`), the empty-prompt
  CLIP embedding computed once;
* :func:`from_murre` -- continue from a Murre checkpoint folder;
* :func:`random_sd2` -- the SD2 architecture with random weights (benchmarks, GPU smoke tests);
* :func:`tiny` -- tiny random models from :mod:`murre.depth.model.tiny` (tests, the CPU learning proof);
  ``vae_path`` loads a VAE fitted by :mod:`murre.training.vae_fit` instead of a random one.
"""
from __future__ import annotations

import copy
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from murre.depth.model.configs import SD2_CROSS_ATTENTION_DIM, SD2_TEXT_TOKENS, ddim_scheduler_config, sd2_unet_config, sd_vae_config
from murre.depth.model.loading import load_diffusers_model
from murre.depth.model.tiny import tiny_unet_config, tiny_vae_config
from murre.depth.model.unet import input_layout

__all__ = ["Components", "from_stable_diffusion", "from_murre", "random_sd2", "tiny"]


@dataclass
class Components:
    unet: torch.nn.Module
    vae: torch.nn.Module
    empty_text_embedding: torch.Tensor  # (1, tokens, cross_attention_dim) float32
    scheduler_config: dict  # DDIM/DDPM noise-schedule config (betas, timesteps, spacing)
    source: str = ""
    info: dict = field(default_factory=dict)  # path (a Murre checkpoint's), inference (its stored defaults)


def _random_embedding(tokens: int, dim: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(int(seed) + 3)
    return torch.randn((1, int(tokens), int(dim)), generator=g)


def from_stable_diffusion(path, scheduler_overrides: dict | None = None, allow_bin_weights: bool = False) -> Components:
    from murre.depth.pipeline import MurrePipeline  # lazy: diffusers, tqdm

    pipe = MurrePipeline.from_stable_diffusion(path, scheduler_config=dict(scheduler_overrides or {}),
                                               allow_bin_weights=allow_bin_weights)
    return Components(pipe.unet, pipe.vae, pipe.empty_text_embedding, dict(pipe.scheduler.config),
                      source=f"stable_diffusion:{path}")


def from_murre(path, allow_bin_weights: bool = False) -> Components:
    from murre.depth.pipeline import MurrePipeline  # lazy: diffusers, tqdm

    if path is None:
        raise ValueError("train_model=murre needs a checkpoint folder: set model.path=... or $MURRE_CHECKPOINT")

    pipe = MurrePipeline.from_pretrained(path, device="cpu", dtype="fp32", allow_bin_weights=allow_bin_weights)
    return Components(pipe.unet, pipe.vae, pipe.empty_text_embedding, dict(pipe.scheduler.config),
                      source=f"murre:{path}", info={"path": str(path), "inference": asdict(pipe.inference_defaults())})


def random_sd2(seed: int = 0, prediction_type: str = "epsilon") -> Components:
    from diffusers import AutoencoderKL, UNet2DConditionModel

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        unet = UNet2DConditionModel(**sd2_unet_config())
        vae = AutoencoderKL(**sd_vae_config())
    return Components(unet, vae, _random_embedding(SD2_TEXT_TOKENS, SD2_CROSS_ATTENTION_DIM, seed),
                      ddim_scheduler_config(prediction_type), source="random_sd2")


def _merged(base: dict, overrides: dict | None) -> dict:
    from omegaconf import DictConfig, OmegaConf

    if isinstance(overrides, DictConfig):  # from Hydra: plain lists, so the checkpoint's configs load weights_only
        overrides = OmegaConf.to_container(overrides, resolve=True)
    cfg = copy.deepcopy(base)
    for k, v in (overrides or {}).items():
        cfg[k] = tuple(v) if isinstance(v, list) else v
    return cfg


def tiny(seed: int = 0, unet: dict | None = None, vae: dict | None = None, vae_path=None,
         text_tokens: int = 2, prediction_type: str = "epsilon") -> Components:
    """Tiny random UNet (``murre.depth.model.tiny.tiny_unet_config`` + ``unet`` overrides) and VAE (random from
    ``tiny_vae_config`` + ``vae`` overrides, or loaded from ``vae_path``); a random (1, ``text_tokens``,
    dim) stand-in for the empty-prompt embedding (2 tokens, like the real unpadded one)."""
    from diffusers import AutoencoderKL, UNet2DConditionModel

    if vae_path is not None:

        vae_model = load_diffusers_model(AutoencoderKL, Path(vae_path))
    else:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed + 1)
            vae_model = AutoencoderKL(**_merged(tiny_vae_config(), vae))
    latent = int(vae_model.config.latent_channels)
    ucfg = _merged(tiny_unet_config(input_layout(latent).in_channels), unet)
    ucfg["out_channels"] = latent
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        unet_model = UNet2DConditionModel(**ucfg)
    emb = _random_embedding(text_tokens, int(unet_model.config.cross_attention_dim), seed)
    return Components(unet_model, vae_model, emb, ddim_scheduler_config(prediction_type),
                      source="tiny" + (f"+vae:{vae_path}" if vae_path else ""))


def vae_architecture(overrides: dict | None = None, base: str = "tiny") -> dict:
    """The VAE config a builder would use (for :mod:`murre.training.vae_fit`)."""

    return _merged(tiny_vae_config() if base == "tiny" else sd_vae_config(), overrides)
