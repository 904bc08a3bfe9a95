# @package _global_
# The CPU learning proof (docs/training.md): python scripts/train.py experiment=tiny_synthetic
# 1. renders 20 training + 4 held-out synthetic scenes (data/splits/tiny_synthetic_*.txt) and triangulates
#    their SfM points from the known cameras (cached under paths.data_dir);
# 2. fits a small VAE on the training frames and freezes it (the stand-in for SD's VAE; cached);
# 3. scores the untrained model, trains a small UNet for trainer.max_time, scores it again on the held-out
#    scenes beside the KNN-densified conditioning it was given (all after RANSAC alignment to the SfM depth).
defaults:
  - override /train_model: tiny_fitted_vae
  - override /vae_fit: default       # fit the stand-in VAE first (murre.training.config.VaeFitOptions)

task_name: tiny_synthetic
threads: 1                 # the 2-core machine is shared: more threads than free cores is slower
validate_before_training: true
validate_after_training: true

vae_fit:
  cache_dir: ${paths.cache_dir}/vae_fit
  architecture: {block_out_channels: [16, 32], norm_num_groups: 8, layers_per_block: 1, latent_channels: 4}
  steps: 600
  batch_size: 12
  lr: 2.0e-3
  depth_fraction: 0.75     # the codec must carry depth well; images only need informative latents
  loss: l1
  num_samples: 320
  seed: ${seed}
  max_seconds: 300

data:
  resolution: [48, 64]     # rendered at 256x192 (so SfM finds points), trained at 64x48

trainer:
  max_steps: 100000
  max_time: "00:00:10:00"  # the UNet trains for 10 minutes
  val_check_interval: 100000
  log_every_n_steps: 20

module:
  prediction_type: v_prediction   # selectable; learns faster than epsilon at this size
  optimizer: {lr: 3.0e-4}
  lr_scheduler: {warmup_steps: 100}
  ema: {enabled: true, decay: 0.999}
  validation: {ensemble_size: 3}
