"""Offline, safe loading of Murre checkpoints and Stable Diffusion v2 folders.

A Murre checkpoint is a diffusers pipeline folder::

    model_index.json          {"_class_name": "MurrePipeline", "unet": ["diffusers", "UNet2DConditionModel"], ...}
    unet/  vae/  scheduler/   (DDIMScheduler or LCMScheduler)
    text_encoder/ tokenizer/  (the authors' release; optional when the embedding below is stored)
    empty_text_embedding.safetensors   (written by MurrePipeline.save_pretrained: the unpadded (1, 2, dim)
                                        embedding of ""; an older padded one is recomputed or refused)

Nothing here touches the network (``local_files_only=True`` everywhere).  Weights are read from
safetensors; pickle ``.bin`` files are refused unless ``allow_bin_weights=True``, and even then they
are read with torch's restricted ``weights_only`` unpickler.  Every problem raises
:class:`CheckpointError` with one line naming the folder or file and what is wrong.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from murre.core.errors import CheckpointError
from murre.depth.model.text import EMBEDDING_FILE, EMPTY_PROMPT_TOKENS, is_unpadded, load_empty_embedding
from murre.depth.model.unet import check_unet, expand_conv_in, input_layout

__all__ = ["CheckpointError", "PIPELINE_CLASS", "read_model_index", "load_diffusers_model", "build_unet_from_sd",
           "load_text_encoder", "load_tokenizer", "load_scheduler", "PipelineParts", "load_murre_parts",
           "load_stable_diffusion_parts", "SCHEDULER_CLASSES"]

log = logging.getLogger(__name__)

PIPELINE_CLASS = "MurrePipeline"
SCHEDULER_CLASSES = ("DDIMScheduler", "LCMScheduler")
REQUIRED = ("unet", "vae", "scheduler")
OPTIONAL = ("text_encoder", "tokenizer")


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"{path}: file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path}: not valid JSON ({e})") from None


def read_model_index(folder: Path | str) -> dict:
    """``model_index.json`` of a pipeline folder, validated to name ``MurrePipeline``."""
    folder = Path(folder)
    if not folder.exists():
        raise CheckpointError(f"{folder}: checkpoint folder does not exist")
    if not folder.is_dir():
        raise CheckpointError(f"{folder}: not a folder (a Murre checkpoint is a diffusers pipeline folder)")
    index_path = folder / "model_index.json"
    if not index_path.is_file():
        what = " (it holds a single model's config.json; pass the pipeline folder above it)" \
            if (folder / "config.json").is_file() else ""
        raise CheckpointError(f"{folder}: no model_index.json, not a diffusers pipeline folder{what}")
    index = _read_json(index_path)
    cls = index.get("_class_name")
    if cls != PIPELINE_CLASS:
        if isinstance(cls, str) and cls.startswith("StableDiffusion"):
            raise CheckpointError(f"{index_path}: a Stable Diffusion pipeline ({cls}), not a Murre checkpoint; "
                                  f"initialise one with MurrePipeline.from_stable_diffusion")
        raise CheckpointError(f"{index_path}: _class_name is {cls!r}, expected {PIPELINE_CLASS!r}")
    return index


def _weight_files(folder: Path, stems: tuple[str, ...]) -> tuple[bool, str | None]:
    """(use_safetensors, variant) for a model folder whose weight files start with one of ``stems``."""
    names = [p.name for p in folder.iterdir() if p.is_file()]
    for ext, safe in ((".safetensors", True), (".bin", False)):
        for stem in stems:
            if f"{stem}{ext}" in names or f"{stem}{ext}.index.json" in names:
                return safe, None
        for stem in stems:
            variants = sorted(n[len(stem) + 1:-len(ext)] for n in names
                              if n.startswith(stem + ".") and n.endswith(ext) and n.count(".") == 2)
            if variants:
                return safe, variants[0]
    raise CheckpointError(f"{folder}: no weights found (expected {stems[0]}.safetensors)")


def _check_weights(folder: Path, stems: tuple[str, ...], allow_bin_weights: bool) -> tuple[bool, str | None]:
    safe, variant = _weight_files(folder, stems)
    if not safe and not allow_bin_weights:
        raise CheckpointError(f"{folder}: only pickle (.bin) weights, refused; convert them to safetensors or "
                              f"pass allow_bin_weights=True (read with torch's weights_only unpickler)")
    return safe, variant


def _first_line(e: BaseException) -> str:
    s = str(e).strip()
    return s.splitlines()[0] if s else type(e).__name__


def load_diffusers_model(cls, folder: Path | str, torch_dtype: torch.dtype | None = None,
                         allow_bin_weights: bool = False):
    """Load a diffusers model (UNet, VAE) from a local folder with config.json + weights."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CheckpointError(f"{folder}: folder does not exist (needed for {cls.__name__})")
    if not (folder / "config.json").is_file():
        raise CheckpointError(f"{folder}: no config.json (needed for {cls.__name__})")
    safe, variant = _check_weights(folder, ("diffusion_pytorch_model",), allow_bin_weights)
    try:
        return cls.from_pretrained(str(folder), use_safetensors=safe, variant=variant, local_files_only=True,
                                   torch_dtype=torch_dtype)
    except Exception as e:
        raise CheckpointError(f"{folder}: cannot load {cls.__name__}: {_first_line(e)}") from e


def build_unet_from_sd(source, torch_dtype: torch.dtype | None = None, allow_bin_weights: bool = False):
    """A trainable Murre UNet from a Stable Diffusion v2 UNet (module, ``unet/`` folder or SD folder).

    ``conv_in`` is widened with :func:`expand_conv_in`; every other weight is loaded unchanged.  The
    config's ``in_channels`` is updated, so ``save_pretrained`` writes a 13-channel UNet that loads back.
    """
    from diffusers import UNet2DConditionModel

    if isinstance(source, (str, Path)):
        folder = Path(source)
        if (folder / "unet").is_dir():
            folder = folder / "unet"
        unet = load_diffusers_model(UNet2DConditionModel, folder, torch_dtype=torch_dtype,
                                    allow_bin_weights=allow_bin_weights)
    elif isinstance(source, UNet2DConditionModel):
        unet = source
    else:
        raise TypeError(f"source must be a UNet2DConditionModel or a folder, got {type(source).__name__}")
    latent = int(unet.config.in_channels)
    if latent == input_layout(int(unet.config.out_channels)).in_channels:
        raise ValueError(f"UNet already has {latent} input channels (a Murre UNet); nothing to expand")
    if int(unet.config.out_channels) != latent:
        raise ValueError(f"Stable Diffusion UNet has in_channels={latent} but out_channels="
                         f"{unet.config.out_channels}; expected equal (a plain latent-diffusion UNet)")
    layout = input_layout(latent)
    unet.conv_in = expand_conv_in(unet.conv_in, layout)
    unet.register_to_config(in_channels=layout.in_channels)
    return unet


def load_text_encoder(folder: Path | str, allow_bin_weights: bool = False):
    from transformers import CLIPTextModel

    folder = Path(folder)
    if not (folder / "config.json").is_file():
        raise CheckpointError(f"{folder}: no config.json (needed for the CLIP text encoder)")
    safe, variant = _check_weights(folder, ("model", "pytorch_model"), allow_bin_weights)
    try:
        return CLIPTextModel.from_pretrained(str(folder), use_safetensors=safe, variant=variant,
                                             local_files_only=True)
    except Exception as e:
        raise CheckpointError(f"{folder}: cannot load CLIPTextModel: {_first_line(e)}") from e


def load_tokenizer(folder: Path | str):
    from transformers import CLIPTokenizer

    folder = Path(folder)
    has_bpe = (folder / "vocab.json").is_file() and (folder / "merges.txt").is_file()
    if not (has_bpe or (folder / "tokenizer.json").is_file()):
        raise CheckpointError(f"{folder}: no tokenizer files (vocab.json + merges.txt, or tokenizer.json)")
    try:
        return CLIPTokenizer.from_pretrained(str(folder), local_files_only=True)
    except Exception as e:
        raise CheckpointError(f"{folder}: cannot load CLIPTokenizer: {_first_line(e)}") from e


def load_scheduler(folder: Path | str, class_name: str | None = None):
    """DDIM or LCM scheduler from ``scheduler_config.json`` (class from the file unless given)."""
    import diffusers

    folder = Path(folder)
    cfg = _read_json(folder / "scheduler_config.json")
    name = class_name or cfg.get("_class_name")
    if name not in SCHEDULER_CLASSES:
        raise CheckpointError(f"{folder / 'scheduler_config.json'}: scheduler {name!r} is not supported "
                              f"(use one of {', '.join(SCHEDULER_CLASSES)})")
    return getattr(diffusers, name).from_config(cfg)


@dataclass
class PipelineParts:
    unet: Any
    vae: Any
    scheduler: Any
    text_encoder: Any = None
    tokenizer: Any = None
    empty_text_embedding: torch.Tensor | None = None
    config: dict = field(default_factory=dict)  # pipeline settings stored in model_index.json


def _component_class(index: dict, name: str) -> str | None:
    entry = index.get(name)
    if isinstance(entry, (list, tuple)) and len(entry) == 2:
        return entry[1]
    return None


def _stale_embedding(folder: Path, index: dict, embedding: torch.Tensor) -> None:
    """A stored empty-prompt embedding padded to more than the 2 unpadded tokens (written by this project
    before the fix, method.md section 5): recomputed from the folder's text encoder, else refused."""
    path = folder / EMBEDDING_FILE
    what = (f"a padded {embedding.shape[1]}-token empty-prompt embedding, not the unpadded "
            f"{EMPTY_PROMPT_TOKENS}-token one")
    if any(_component_class(index, name) is None or not (folder / name).is_dir() for name in OPTIONAL):
        raise CheckpointError(f"{path}: {what} (written by murre before the fix); delete it and add the Stable "
                              f"Diffusion 2 text_encoder/ and tokenizer/ folders (listed in model_index.json) so "
                              f"it is recomputed, or compute it with murre.depth.model.text.encode_empty_prompt")
    log.warning("%s: %s (written by murre before the fix); recomputing it from text_encoder/ and tokenizer/ "
                "(save the pipeline again to update the file)", path, what)
    return None


def load_murre_parts(folder: Path | str, torch_dtype: torch.dtype | None = None, with_text_encoder: bool | None = None,
                     allow_bin_weights: bool = False) -> PipelineParts:
    """Read every component of a Murre checkpoint (released layout or ``save_pretrained`` output).

    ``with_text_encoder``: None loads text_encoder/tokenizer only when no empty embedding is stored.
    """
    from diffusers import AutoencoderKL, UNet2DConditionModel

    folder = Path(folder)
    index = read_model_index(folder)
    for name in REQUIRED:
        if _component_class(index, name) is None:
            raise CheckpointError(f"{folder / 'model_index.json'}: no {name!r} component")
        if not (folder / name).is_dir():
            raise CheckpointError(f"{folder}: missing {name}/ folder")
    for name, expected in (("unet", "UNet2DConditionModel"), ("vae", "AutoencoderKL")):
        got = _component_class(index, name)
        if got != expected:
            raise CheckpointError(f"{folder / 'model_index.json'}: {name} is {got!r}, expected {expected!r}")

    vae_cfg = _read_json(folder / "vae" / "config.json")
    unet_cfg = _read_json(folder / "unet" / "config.json")
    latent = int(vae_cfg.get("latent_channels", 4))
    need = input_layout(latent).in_channels
    if int(unet_cfg.get("in_channels", -1)) != need:
        raise CheckpointError(f"{folder / 'unet' / 'config.json'}: in_channels={unet_cfg.get('in_channels')}, "
                              f"a Murre UNet needs {need} (3 x {latent} latent channels + 1 distance)")

    try:
        embedding = load_empty_embedding(folder)
    except ValueError as e:
        raise CheckpointError(str(e)) from None
    if embedding is not None and not is_unpadded(embedding):
        embedding = _stale_embedding(folder, index, embedding)
    want_text = embedding is None if with_text_encoder is None else with_text_encoder
    text_encoder = tokenizer = None
    if want_text:
        for name in OPTIONAL:
            if _component_class(index, name) is None or not (folder / name).is_dir():
                raise CheckpointError(f"{folder}: no stored empty-prompt embedding and no {name}/ to compute it")
        text_encoder = load_text_encoder(folder / "text_encoder", allow_bin_weights)
        tokenizer = load_tokenizer(folder / "tokenizer")

    unet = load_diffusers_model(UNet2DConditionModel, folder / "unet", torch_dtype, allow_bin_weights)
    vae = load_diffusers_model(AutoencoderKL, folder / "vae", torch_dtype, allow_bin_weights)
    try:
        check_unet(unet, int(vae.config.latent_channels), where=str(folder / "unet"))
    except ValueError as e:
        raise CheckpointError(str(e)) from None
    scheduler = load_scheduler(folder / "scheduler", _component_class(index, "scheduler"))
    config = {k: v for k, v in index.items() if not k.startswith("_") and k not in REQUIRED + OPTIONAL}
    return PipelineParts(unet, vae, scheduler, text_encoder, tokenizer, embedding, config)


def load_stable_diffusion_parts(folder: Path | str, torch_dtype: torch.dtype | None = None,
                                allow_bin_weights: bool = False) -> PipelineParts:
    """Components of a Stable Diffusion v2 folder; the scheduler is converted to DDIM (same config)."""
    from diffusers import AutoencoderKL, DDIMScheduler, UNet2DConditionModel

    folder = Path(folder)
    if not folder.is_dir():
        raise CheckpointError(f"{folder}: Stable Diffusion folder does not exist")
    index_path = folder / "model_index.json"
    if index_path.is_file() and _read_json(index_path).get("_class_name") == PIPELINE_CLASS:
        raise CheckpointError(f"{folder}: already a Murre checkpoint; load it with MurrePipeline.from_pretrained")
    for name in REQUIRED + OPTIONAL:
        if not (folder / name).is_dir():
            raise CheckpointError(f"{folder}: missing {name}/ folder (expected a Stable Diffusion v2 folder)")
    unet = load_diffusers_model(UNet2DConditionModel, folder / "unet", torch_dtype, allow_bin_weights)
    vae = load_diffusers_model(AutoencoderKL, folder / "vae", torch_dtype, allow_bin_weights)
    sched_cfg = _read_json(folder / "scheduler" / "scheduler_config.json")
    scheduler = DDIMScheduler.from_config(sched_cfg)
    text_encoder = load_text_encoder(folder / "text_encoder", allow_bin_weights)
    tokenizer = load_tokenizer(folder / "tokenizer")
    return PipelineParts(unet, vae, scheduler, text_encoder, tokenizer, None, {})
