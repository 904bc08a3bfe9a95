# @package model
# SD2-size UNet and VAE with random weights (benchmarks and GPU smoke tests; no weights needed).
_target_: murre.training.components.random_sd2
seed: ${seed}
