# @package model
# The paper: Stable Diffusion 2 weights from a local folder; conv_in widened 4 -> 13 (copies / 3, distance
# channel zero); the empty-prompt CLIP embedding computed once; DDIM for inference with the SD2 schedule.
_target_: murre.training.components.from_stable_diffusion
path: ${paths.sd2}
scheduler_overrides: {timestep_spacing: trailing, steps_offset: 0}
allow_bin_weights: false
