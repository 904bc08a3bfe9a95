"""Tiny, randomly initialised Murre components for tests (training and inference reuse them).

Sizes follow diffusers' own tests: UNet and VAE with ``block_out_channels=(32, 64)``, a 2-layer CLIP text
model of width 32, and a CLIP BPE tokenizer built from a vocabulary and merges written locally.  The
VAE halves the resolution once and the UNet once, so inputs are padded to multiples of 4.

Everything is deterministic in ``seed`` and never touches the network.
"""
from __future__ import annotations

import json
from pathlib import Path

import torch

from murre.depth.model.configs import ddim_scheduler_config
from murre.depth.model.text import EMPTY_PROMPT_TOKENS
from murre.depth.model.unet import input_layout

__all__ = [
    "TINY_LATENT_CHANNELS", "TINY_TEXT_DIM", "tiny_unet_config", "tiny_vae_config", "tiny_text_config",
    "build_tiny_unet", "build_tiny_vae", "build_tiny_text_encoder", "write_tiny_tokenizer",
    "build_tiny_tokenizer", "build_tiny_pipeline", "save_tiny_release", "save_tiny_stable_diffusion",
]

TINY_LATENT_CHANNELS = 4
TINY_TEXT_DIM = 32
TINY_MAX_TOKENS = 8


def tiny_unet_config(in_channels: int | None = None) -> dict:
    return dict(
        sample_size=8,
        in_channels=in_channels if in_channels is not None else input_layout(TINY_LATENT_CHANNELS).in_channels,
        out_channels=TINY_LATENT_CHANNELS,
        down_block_types=("DownBlock2D", "CrossAttnDownBlock2D"),
        up_block_types=("CrossAttnUpBlock2D", "UpBlock2D"),
        block_out_channels=(32, 64),
        layers_per_block=1,
        attention_head_dim=(2, 4),
        cross_attention_dim=TINY_TEXT_DIM,
        use_linear_projection=True,
        norm_num_groups=32,
    )


def tiny_vae_config() -> dict:
    return dict(
        in_channels=3,
        out_channels=3,
        down_block_types=("DownEncoderBlock2D",) * 2,
        up_block_types=("UpDecoderBlock2D",) * 2,
        block_out_channels=(32, 64),
        layers_per_block=1,
        latent_channels=TINY_LATENT_CHANNELS,
        norm_num_groups=32,
        sample_size=32,
        scaling_factor=0.18215,
    )


_VOCAB_WORDS = ("a", "b", "c", "depth", "image", "photo")


def _tiny_vocab() -> tuple[dict[str, int], list[str]]:
    tokens = ["<|startoftext|>", "<|endoftext|>", "!"]
    tokens += sorted({ch for w in _VOCAB_WORDS for ch in w})
    tokens += [f"{ch}</w>" for ch in sorted({ch for w in _VOCAB_WORDS for ch in w})]
    merges: list[str] = []
    for w in _VOCAB_WORDS:  # merge left to right: "d e" -> "de", "de p" -> "dep", ..., last piece gets </w>
        piece = w[0]
        for i, ch in enumerate(w[1:], start=1):
            right = ch + ("</w>" if i == len(w) - 1 else "")
            merged = piece + right
            if f"{piece} {right}" not in merges:
                merges.append(f"{piece} {right}")
            if merged not in tokens:
                tokens.append(merged)
            piece = merged
    return {t: i for i, t in enumerate(tokens)}, merges


def tiny_text_config():
    from transformers import CLIPTextConfig

    vocab, _ = _tiny_vocab()
    return CLIPTextConfig(vocab_size=len(vocab), hidden_size=TINY_TEXT_DIM, intermediate_size=37,
                          num_hidden_layers=2, num_attention_heads=4, max_position_embeddings=TINY_MAX_TOKENS,
                          bos_token_id=0, eos_token_id=1, pad_token_id=1, projection_dim=TINY_TEXT_DIM)


def build_tiny_unet(seed: int = 0, in_channels: int | None = None):
    from diffusers import UNet2DConditionModel

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return UNet2DConditionModel(**tiny_unet_config(in_channels)).eval()


def build_tiny_vae(seed: int = 0):
    from diffusers import AutoencoderKL

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed + 1)
        return AutoencoderKL(**tiny_vae_config()).eval()


def build_tiny_text_encoder(seed: int = 0):
    from transformers import CLIPTextModel

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed + 2)
        return CLIPTextModel(tiny_text_config()).eval()


def write_tiny_tokenizer(folder: Path | str) -> Path:
    """Write ``vocab.json``, ``merges.txt`` and ``tokenizer_config.json`` of a tiny CLIP BPE tokenizer."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    vocab, merges = _tiny_vocab()
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n" + "\n".join(merges) + "\n")
    (folder / "tokenizer_config.json").write_text(json.dumps(
        {"tokenizer_class": "CLIPTokenizer", "model_max_length": TINY_MAX_TOKENS,
         "bos_token": "<|startoftext|>", "eos_token": "<|endoftext|>", "pad_token": "<|endoftext|>",
         "unk_token": "<|endoftext|>"}))
    return folder


def build_tiny_tokenizer(folder: Path | str):
    from transformers import CLIPTokenizer

    return CLIPTokenizer.from_pretrained(str(write_tiny_tokenizer(folder)), local_files_only=True)


def _scheduler():
    from diffusers import DDIMScheduler

    return DDIMScheduler(**ddim_scheduler_config())


def build_tiny_pipeline(seed: int = 0, tokenizer_dir: Path | str | None = None, **config):
    """An in-memory fp32 CPU :class:`~murre.depth.pipeline.MurrePipeline` with tiny random components.

    With ``tokenizer_dir`` the empty embedding is computed from a tiny text encoder + tokenizer (kept on
    the pipeline); without, a random embedding of the right shape is stored instead.
    """
    from murre.depth.pipeline import MurrePipeline  # lazy: diffusers, tqdm

    unet, vae = build_tiny_unet(seed), build_tiny_vae(seed)
    if tokenizer_dir is not None:
        return MurrePipeline(unet=unet, vae=vae, scheduler=_scheduler(), text_encoder=build_tiny_text_encoder(seed),
                             tokenizer=build_tiny_tokenizer(tokenizer_dir), **config)
    g = torch.Generator().manual_seed(seed + 3)
    emb = torch.randn((1, EMPTY_PROMPT_TOKENS, TINY_TEXT_DIM), generator=g)
    return MurrePipeline(unet=unet, vae=vae, scheduler=_scheduler(), empty_text_embedding=emb, **config)


def _write_index(folder: Path, class_name: str, components: dict[str, tuple[str, str]], extra: dict) -> None:
    import diffusers

    index = {"_class_name": class_name, "_diffusers_version": diffusers.__version__}
    index.update({k: list(v) for k, v in components.items()})
    index.update(extra)
    (folder / "model_index.json").write_text(json.dumps(index, indent=2))


def _save_sd_folder(folder: Path | str, seed: int, unet_in_channels: int | None, class_name: str,
                    config: dict) -> Path:
    """Write tiny UNet, VAE, DDIM scheduler, text encoder and tokenizer plus ``model_index.json``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    build_tiny_unet(seed, in_channels=unet_in_channels).save_pretrained(folder / "unet", safe_serialization=True)
    build_tiny_vae(seed).save_pretrained(folder / "vae", safe_serialization=True)
    _scheduler().save_pretrained(folder / "scheduler")
    build_tiny_text_encoder(seed).save_pretrained(folder / "text_encoder", safe_serialization=True)
    write_tiny_tokenizer(folder / "tokenizer")
    _write_index(folder, class_name, {
        "unet": ("diffusers", "UNet2DConditionModel"), "vae": ("diffusers", "AutoencoderKL"),
        "scheduler": ("diffusers", "DDIMScheduler"), "text_encoder": ("transformers", "CLIPTextModel"),
        "tokenizer": ("transformers", "CLIPTokenizer")}, config)
    return folder


def save_tiny_release(folder: Path | str, seed: int = 0, unet_in_channels: int | None = None, **config) -> Path:
    """Write a tiny checkpoint in the authors' released layout (text_encoder/ + tokenizer/, no stored
    embedding).  ``unet_in_channels`` lets tests write a deliberately wrong UNet; ``config`` goes into
    ``model_index.json`` (pipeline defaults)."""
    return _save_sd_folder(folder, seed, unet_in_channels, "MurrePipeline", config)


def save_tiny_stable_diffusion(folder: Path | str, seed: int = 0) -> Path:
    """Write a tiny Stable-Diffusion-v2-like folder (4-channel UNet, DDIM scheduler)."""
    return _save_sd_folder(folder, seed, TINY_LATENT_CHANNELS, "StableDiffusionPipeline", {})
