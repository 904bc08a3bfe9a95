"""The empty-prompt CLIP embedding: Murre's only text conditioning, computed once and stored.

``""`` is tokenised WITHOUT padding, as the authors' release and Marigold do: the tokens are just the
tokenizer's start and end tokens, so the embedding is (1, 2, hidden) -- (1, 2, 1024) for SD2 -- not the
(1, 77, hidden) of a prompt padded to ``model_max_length`` (method.md section 5).  The UNet's
cross-attention attends over these 2 tokens; 77 padding tokens would change every output.

Stored beside the pipeline as ``empty_text_embedding.safetensors`` (one float32 tensor, key
``empty_text_embedding``, shape (1, 2, cross_attention_dim)), so inference needs no text encoder.
Folders written by this project before that fix hold a padded embedding (more than 2 tokens):
:func:`is_unpadded` tells them apart and :mod:`murre.depth.model.loading` recomputes or refuses them.
"""
from __future__ import annotations

from pathlib import Path

import torch

__all__ = ["EMBEDDING_FILE", "EMBEDDING_KEY", "EMPTY_PROMPT_TOKENS", "empty_prompt_ids", "encode_empty_prompt",
           "is_unpadded", "save_empty_embedding", "load_empty_embedding"]

EMBEDDING_FILE = "empty_text_embedding.safetensors"
EMBEDDING_KEY = "empty_text_embedding"
EMPTY_PROMPT_TOKENS = 2  # start + end token: the empty prompt, unpadded


def empty_prompt_ids(tokenizer) -> torch.Tensor:
    """(1, 2) token ids of ``""`` without padding: the tokenizer's start and end tokens."""
    ids = tokenizer("", padding="do_not_pad", max_length=tokenizer.model_max_length, truncation=True,
                    return_tensors="pt").input_ids
    if ids.shape != (1, EMPTY_PROMPT_TOKENS):
        raise ValueError(f"the tokenizer gives {tuple(ids.shape)} ids for the empty prompt, expected "
                         f"(1, {EMPTY_PROMPT_TOKENS}) (start and end tokens); is it a CLIP tokenizer?")
    return ids


@torch.no_grad()
def encode_empty_prompt(tokenizer, text_encoder) -> torch.Tensor:
    """(1, 2, hidden) float32 CPU embedding of ``""``: the text encoder's last hidden state over the start
    and end tokens (no padding)."""
    device = next(text_encoder.parameters()).device
    out = text_encoder(empty_prompt_ids(tokenizer).to(device))[0]
    return out.detach().float().cpu().contiguous()


def is_unpadded(embedding: torch.Tensor) -> bool:
    """Whether ``embedding`` (1, tokens, dim) has the unpadded empty prompt's token count."""
    return embedding.dim() == 3 and embedding.shape[1] == EMPTY_PROMPT_TOKENS


def save_empty_embedding(embedding: torch.Tensor, folder: Path | str) -> Path:
    from safetensors.torch import save_file

    path = Path(folder) / EMBEDDING_FILE
    save_file({EMBEDDING_KEY: embedding.detach().float().cpu().contiguous()}, str(path))
    return path


def load_empty_embedding(folder: Path | str) -> torch.Tensor | None:
    """The stored embedding (any token count; see :func:`is_unpadded`), or ``None`` when ``folder`` has none."""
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
