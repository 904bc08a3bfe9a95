"""Latent codec: the frozen SD VAE as Murre uses it (method.md section 5).

* image in [-1, 1] -> encoder -> *mean* of the latent distribution (never a sample) x scaling factor;
* normalised depth n in [0, 1] -> 2n - 1 -> replicated to 3 channels -> the same encoder;
* decoding: latent / scaling -> decoder -> mean over the 3 output channels -> clip [-1, 1] -> (x + 1) / 2.

The scaling factor (0.18215 for SD) and the optional shift factor come from the VAE config.  Inputs are
cast to the VAE's dtype and memory format; outputs are float32.  The VAE is frozen: these functions
run without autograd.
"""
from __future__ import annotations

import torch

__all__ = ["vae_scale_factor", "encode_image", "encode_depth", "decode_depth", "latent_scaling"]


def vae_scale_factor(vae) -> int:
    """Spatial down-sampling of the VAE: 2 ** (number of encoder blocks - 1) (8 for SD)."""
    return 2 ** (len(vae.config.block_out_channels) - 1)


def latent_scaling(vae) -> tuple[float, float]:
    """(scaling_factor, shift_factor) from the VAE config (shift 0 when the config has none)."""
    scale = float(vae.config.scaling_factor)
    shift = getattr(vae.config, "shift_factor", None)
    return scale, float(shift) if shift is not None else 0.0


def _vae_input(vae, x: torch.Tensor) -> torch.Tensor:
    p = next(vae.parameters())
    x = x.to(device=p.device, dtype=p.dtype)
    if p.dim() == 4 and p.is_contiguous(memory_format=torch.channels_last) and not p.is_contiguous():
        x = x.contiguous(memory_format=torch.channels_last)
    return x


def _encode(vae, x: torch.Tensor) -> torch.Tensor:
    scale, shift = latent_scaling(vae)
    mean = vae.encode(_vae_input(vae, x)).latent_dist.mean
    return ((mean.float() - shift) * scale).contiguous()


@torch.no_grad()
def encode_image(vae, image: torch.Tensor) -> torch.Tensor:
    """(B, 3, H, W) image in [-1, 1] -> (B, L, H/f, W/f) float32 latent."""
    if image.dim() != 4 or image.shape[1] != 3:
        raise ValueError(f"image must be (B, 3, H, W), got {tuple(image.shape)}")
    return _encode(vae, image)


@torch.no_grad()
def encode_depth(vae, depth: torch.Tensor) -> torch.Tensor:
    """(B, 1, H, W) normalised depth in [0, 1] -> (B, L, H/f, W/f) float32 latent (2n-1, 3 channels)."""
    if depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"depth must be (B, 1, H, W), got {tuple(depth.shape)}")
    return _encode(vae, (depth * 2.0 - 1.0).expand(-1, 3, -1, -1))


@torch.no_grad()
def decode_depth(vae, latents: torch.Tensor) -> torch.Tensor:
    """(B, L, h, w) latent -> (B, 1, h*f, w*f) float32 normalised depth in [0, 1]."""
    if latents.dim() != 4:
        raise ValueError(f"latents must be (B, L, h, w), got {tuple(latents.shape)}")
    scale, shift = latent_scaling(vae)
    out = vae.decode(_vae_input(vae, latents.float() / scale + shift)).sample
    return ((out.float().mean(dim=1, keepdim=True).clamp(-1.0, 1.0) + 1.0) / 2.0).contiguous()
