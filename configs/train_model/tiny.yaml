# @package model
# Tiny random UNet + VAE (murre.depth.model.tiny): tests and the debug run.
_target_: murre.training.components.tiny
seed: ${seed}
unet: null        # overrides of murre.depth.model.tiny.tiny_unet_config
vae: null         # overrides of murre.depth.model.tiny.tiny_vae_config
vae_path: null    # a diffusers AutoencoderKL folder (the fitted stand-in VAE)
text_tokens: 2    # tokens of the random stand-in empty-prompt embedding (the real one: start + end)
