# @package model
# The CPU learning proof: a small UNet; the VAE is fitted on the training data first (see vae_fit in
# experiment/tiny_synthetic.yaml) and then frozen, standing in for SD's.
_target_: murre.training.components.tiny
seed: ${seed}
unet:
  block_out_channels: [64, 128, 128]
  down_block_types: [DownBlock2D, CrossAttnDownBlock2D, CrossAttnDownBlock2D]
  up_block_types: [CrossAttnUpBlock2D, CrossAttnUpBlock2D, UpBlock2D]
  layers_per_block: 1
  attention_head_dim: [4, 8, 8]
vae: null
vae_path: null   # filled in by the run with the fitted VAE
text_tokens: 2
