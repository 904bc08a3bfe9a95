"""The Murre UNet: a Stable Diffusion v2 ``UNet2DConditionModel`` with a widened input convolution.

UNet input, in this order (the released checkpoint depends on it, method.md section 5)::

    image latent (L) | densified-depth latent (L) | distance map at latent size (1) | noisy depth latent (L)

with ``L`` the VAE's ``latent_channels`` (4 for SD), so ``3 L + 1 = 13`` channels.  All counts come from
the configs; :class:`InputLayout` is the one place that knows the order.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

__all__ = [
    "InputLayout", "input_layout", "expand_conv_in", "check_unet",
    "unet_downsampling_factor",
]

NUM_LATENT_GROUPS = 3  # image, densified depth, noisy depth
DISTANCE_CHANNELS = 1


@dataclass(frozen=True)
class InputLayout:
    """Channel slices of the UNet input for a given latent width."""

    latent_channels: int
    distance_channels: int = DISTANCE_CHANNELS

    @property
    def image(self) -> slice:
        return slice(0, self.latent_channels)

    @property
    def dense(self) -> slice:
        return slice(self.latent_channels, 2 * self.latent_channels)

    @property
    def distance(self) -> slice:
        return slice(2 * self.latent_channels, 2 * self.latent_channels + self.distance_channels)

    @property
    def noisy(self) -> slice:
        start = 2 * self.latent_channels + self.distance_channels
        return slice(start, start + self.latent_channels)

    @property
    def condition_channels(self) -> int:
        """Channels before the noisy latent (image + dense + distance)."""
        return 2 * self.latent_channels + self.distance_channels

    @property
    def in_channels(self) -> int:
        return NUM_LATENT_GROUPS * self.latent_channels + self.distance_channels

    @property
    def latent_slices(self) -> tuple[slice, slice, slice]:
        return self.image, self.dense, self.noisy


def input_layout(latent_channels: int) -> InputLayout:
    if latent_channels < 1:
        raise ValueError(f"latent_channels must be >= 1, got {latent_channels}")
    return InputLayout(int(latent_channels))


def expand_conv_in(conv: nn.Conv2d, layout: InputLayout) -> nn.Conv2d:
    """Widen a pretrained ``conv_in`` (``L`` input channels) to the Murre input layout.

    The pretrained kernel is copied into each of the three latent groups and divided by 3, so an input
    whose three latents are equal produces the pretrained activation; the distance channel's kernel is
    zero (the pretrained network is unchanged until training uses it); the bias is kept.
    """
    if not isinstance(conv, nn.Conv2d):
        raise TypeError(f"conv_in must be an nn.Conv2d, got {type(conv).__name__}")
    if conv.in_channels != layout.latent_channels:
        raise ValueError(f"conv_in has {conv.in_channels} input channels; expected the pretrained "
                         f"{layout.latent_channels} (latent_channels) to expand to {layout.in_channels}")
    if conv.groups != 1:
        raise ValueError(f"conv_in with groups={conv.groups} cannot be expanded (expected groups=1)")
    new = nn.Conv2d(layout.in_channels, conv.out_channels, conv.kernel_size, stride=conv.stride,
                    padding=conv.padding, dilation=conv.dilation, bias=conv.bias is not None,
                    padding_mode=conv.padding_mode, device=conv.weight.device, dtype=conv.weight.dtype)
    with torch.no_grad():
        w = torch.zeros_like(new.weight)
        for sl in layout.latent_slices:
            w[:, sl] = conv.weight / NUM_LATENT_GROUPS
        new.weight.copy_(w)
        if conv.bias is not None:
            new.bias.copy_(conv.bias)
    new.weight.requires_grad_(conv.weight.requires_grad)
    if new.bias is not None:
        new.bias.requires_grad_(conv.bias.requires_grad)
    return new


def unet_downsampling_factor(unet) -> int:
    """Spatial reduction inside the UNet: 2 ** (number of down blocks - 1)."""
    return 2 ** (len(unet.config.down_block_types) - 1)


def check_unet(unet, latent_channels: int, where: str = "unet") -> InputLayout:
    """Raise ``ValueError`` unless ``unet`` takes the Murre input for ``latent_channels``-wide latents."""
    layout = input_layout(latent_channels)
    cfg_in = int(unet.config.in_channels)
    conv_in = int(unet.conv_in.in_channels)
    if cfg_in != layout.in_channels or conv_in != layout.in_channels:
        hint = (" (this looks like a plain Stable Diffusion UNet: build one with "
                "MurrePipeline.from_stable_diffusion / murre.depth.model.build_unet_from_sd)"
                if conv_in == latent_channels else "")
        raise ValueError(f"{where}: conv_in has {conv_in} input channels (config in_channels={cfg_in}); a Murre "
                         f"UNet needs {layout.in_channels} = 3 x {latent_channels} latent + 1 distance{hint}")
    if int(unet.config.out_channels) != latent_channels:
        raise ValueError(f"{where}: out_channels={unet.config.out_channels}, expected the VAE's "
                         f"latent_channels={latent_channels}")
    return layout
