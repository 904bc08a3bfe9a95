"""Lightning checkpoint -> Murre pipeline folder (``MurrePipeline.from_pretrained`` loads it).

Everything needed is inside the checkpoint (``checkpoint["murre"]``: UNet / VAE / scheduler configs,
the empty-text embedding, pipeline settings; the weights in ``state_dict``; the EMA average in
``checkpoint["murre_ema"]``), so exporting needs neither the training config nor the original SD2
folder.  The checkpoint is read with ``torch.load(weights_only=True)``.
"""
from __future__ import annotations

import json
from pathlib import Path

import torch

from murre.core.errors import CheckpointError
from murre.depth.model.text import EMPTY_PROMPT_TOKENS, is_unpadded
from murre.training.config import check_training_checkpoint

__all__ = ["load_training_checkpoint", "pipeline_from_checkpoint", "export_pipeline"]


def load_training_checkpoint(path: Path | str) -> dict:
    """The checkpoint's contents (``torch.load(weights_only=True)``); a missing, empty, truncated or foreign file
    is a :class:`~murre.core.errors.CheckpointError` naming it."""
    path = check_training_checkpoint(path, "checkpoint")
    try:
        ckpt = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch's reader errors (corrupt entries, unpickling refused)
        raise CheckpointError(f"{path}: unreadable checkpoint ({str(e).splitlines()[0] if str(e) else type(e).__name__})") \
            from None
    if not isinstance(ckpt, dict) or "murre" not in ckpt or "state_dict" not in ckpt:
        raise CheckpointError(f"{path}: not a Murre training checkpoint (no 'murre' metadata); was it written by "
                              f"scripts/train.py?")
    return ckpt


def _sub_state(state: dict, prefix: str) -> dict:
    return {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}


def pipeline_from_checkpoint(ckpt: dict | Path | str, weights: str = "auto", **pipeline_overrides):
    """A float32 CPU :class:`MurrePipeline` from a training checkpoint; ``weights``: auto | ema | raw."""
    import diffusers
    from diffusers import AutoencoderKL, UNet2DConditionModel

    from murre.depth.pipeline import MurrePipeline  # lazy: diffusers, tqdm

    where = "the checkpoint"
    if not isinstance(ckpt, dict):
        where = str(ckpt)
        ckpt = load_training_checkpoint(ckpt)
    if weights not in ("auto", "ema", "raw"):
        raise ValueError("weights must be auto, ema or raw")
    meta = ckpt["murre"]
    emb = meta["empty_text_embedding"]
    if not is_unpadded(emb):
        raise ValueError(f"{where}: its empty-prompt embedding has {emb.shape[1]} tokens, not the unpadded "
                         f"{EMPTY_PROMPT_TOKENS} (trained by murre before the fix, method.md section 5); its UNet "
                         f"learnt that padded embedding, which murre no longer loads: retrain it")
    state = ckpt["state_dict"]
    unet = UNet2DConditionModel.from_config(dict(meta["unet_config"]))
    prefix = meta.get("export_unet", "unet.")  # LCM distillation exports its target UNet
    unet_state = _sub_state(state, prefix)
    ema = ckpt.get("murre_ema") if prefix == "unet." else None
    if weights == "ema" and ema is None and prefix == "unet.":
        raise ValueError("the checkpoint has no EMA weights (trained with module.ema.enabled=false); use --weights raw")
    used = "raw" if prefix == "unet." else prefix.rstrip(".")
    if ema is not None and weights in ("auto", "ema"):
        unet_state.update({n: s for n, s in zip(ema["names"], ema["shadow"])})
        used = "ema"
    unet.load_state_dict({k: v.float() for k, v in unet_state.items()})
    vae = AutoencoderKL.from_config(dict(meta["vae_config"]))
    vae.load_state_dict({k: v.float() for k, v in _sub_state(state, "vae.").items()})
    scheduler = getattr(diffusers, meta.get("scheduler_class", "DDIMScheduler")).from_config(dict(meta["scheduler_config"]))
    cfg = {**dict(meta.get("pipeline_config", {})), **pipeline_overrides}
    pipe = MurrePipeline(unet=unet.eval(), vae=vae.eval(), scheduler=scheduler,
                         empty_text_embedding=meta["empty_text_embedding"].float(), **cfg)
    pipe._murre_export_info = {"weights": used, "global_step": int(ckpt.get("global_step", -1)),
                               "epoch": int(ckpt.get("epoch", -1)), "source": meta.get("source", "")}
    return pipe


def export_pipeline(ckpt_path: Path | str, out_dir: Path | str, weights: str = "auto", **pipeline_overrides) -> Path:
    """Write ``out_dir`` (a diffusers pipeline folder + ``training_info.json``); returns it."""
    pipe = pipeline_from_checkpoint(ckpt_path, weights=weights, **pipeline_overrides)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pipe.save_pretrained(out)
    info = {**pipe._murre_export_info, "checkpoint": str(Path(ckpt_path).resolve())}
    (out / "training_info.json").write_text(json.dumps(info, indent=2) + "\n")
    return out
