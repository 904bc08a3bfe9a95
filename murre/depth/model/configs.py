"""Architecture configs: full-size Stable Diffusion v2 (for benchmarks) and scheduler defaults.

These are the published SD2 configs (no weights); building from them gives random-weight models of the
real size, which is what ``scripts/bench_inference.py`` times.
"""
from __future__ import annotations

from murre.depth.model.unet import input_layout

__all__ = ["sd2_unet_config", "sd_vae_config", "ddim_scheduler_config", "SD2_CROSS_ATTENTION_DIM",
           "SD2_TEXT_TOKENS"]

SD2_CROSS_ATTENTION_DIM = 1024
SD2_TEXT_TOKENS = 2  # tokens of the empty-prompt embedding: start + end, unpadded (method.md section 5)
SD_LATENT_CHANNELS = 4


def sd2_unet_config(in_channels: int | None = None) -> dict:
    """SD2 UNet config; ``in_channels`` defaults to the Murre layout (13)."""
    return dict(
        sample_size=96,
        in_channels=in_channels if in_channels is not None else input_layout(SD_LATENT_CHANNELS).in_channels,
        out_channels=SD_LATENT_CHANNELS,
        down_block_types=("CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"),
        up_block_types=("UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"),
        block_out_channels=(320, 640, 1280, 1280),
        layers_per_block=2,
        attention_head_dim=(5, 10, 20, 20),
        cross_attention_dim=SD2_CROSS_ATTENTION_DIM,
        use_linear_projection=True,
        norm_num_groups=32,
        norm_eps=1e-5,
        flip_sin_to_cos=True,
        freq_shift=0,
        act_fn="silu",
    )


def sd_vae_config() -> dict:
    """The Stable Diffusion (v1/v2) ``AutoencoderKL`` config."""
    return dict(
        in_channels=3,
        out_channels=3,
        down_block_types=("DownEncoderBlock2D",) * 4,
        up_block_types=("UpDecoderBlock2D",) * 4,
        block_out_channels=(128, 256, 512, 512),
        layers_per_block=2,
        latent_channels=SD_LATENT_CHANNELS,
        norm_num_groups=32,
        sample_size=768,
        scaling_factor=0.18215,
        act_fn="silu",
    )


def ddim_scheduler_config(prediction_type: str = "epsilon", timestep_spacing: str = "trailing") -> dict:
    """SD2's DDIM noise schedule (scaled-linear betas 0.00085..0.012, 1000 steps).

    ``timestep_spacing="trailing"`` starts few-step sampling at the last training timestep (pure noise),
    which is what 1-4 step inference needs; the released checkpoint's own scheduler config wins when
    loading it.
    """
    return dict(
        num_train_timesteps=1000,
        beta_start=0.00085,
        beta_end=0.012,
        beta_schedule="scaled_linear",
        clip_sample=False,
        set_alpha_to_one=False,
        steps_offset=0 if timestep_spacing == "trailing" else 1,
        prediction_type=prediction_type,
        timestep_spacing=timestep_spacing,
    )
