"""The empty-prompt CLIP embedding: Murre's only text conditioning, computed once and stored.

Stored beside the pipeline as ``empty_text_embedding.safetensors`` (one float32 tensor, key
``empty_text_embedding``, shape (1, tokens, cross_attention_dim)), so inference needs no text encoder.
"""
from __future__ import annotations

from pathlib import Path

import torch

__all__ = ["EMBEDDING_FILE", "EMBEDDING_KEY", "encode_empty_prompt", "save_empty_embedding",
           "load_empty_embedding"]

EMBEDDING_FILE = "empty_text_embedding.safetensors"
EMBEDDING_KEY = "empty_text_embedding"


@torch.no_grad()
def encode_empty_prompt(tokenizer, text_encoder) -> torch.Tensor:
    """(1, model_max_length, hidden) float32 CPU embedding of ``""`` (padded like SD's prompts)."""
    tokens = tokenizer("", padding="max_length", max_length=tokenizer.model_max_length, truncation=True,
                       return_tensors="pt")
    device = next(text_encoder.parameters()).device
    out = text_encoder(tokens.input_ids.to(device))[0]
    return out.detach().float().cpu().contiguous()


def save_empty_embedding(embedding: torch.Tensor, folder: Path | str) -> Path:
    from safetensors.torch import save_file

    path = Path(folder) / EMBEDDING_FILE
    save_file({EMBEDDING_KEY: embedding.detach().float().cpu().contiguous()}, str(path))
    return path


def load_empty_embedding(folder: Path | str) -> torch.Tensor | None:
    """The stored embedding, or ``None`` when ``folder`` has none."""
    from safetensors.torch import load_file

    path = Path(folder) / EMBEDDING_FILE
    if not path.is_file():
        return None
    tensors = load_file(str(path))
    if EMBEDDING_KEY not in tensors:
        raise ValueError(f"{path}: no tensor named {EMBEDDING_KEY!r} (found {sorted(tensors)})")
    emb = tensors[EMBEDDING_KEY].float()
    if emb.dim() != 3 or emb.shape[0] != 1:
        raise ValueError(f"{path}: expected shape (1, tokens, dim), got {tuple(emb.shape)}")
    return emb
