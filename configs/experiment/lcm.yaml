# @package _global_
# Latent consistency distillation (the paper's supplementary) of a trained Murre checkpoint folder:
#   MURRE_CHECKPOINT=/models/murre-mine python scripts/train.py experiment=lcm data=paper trainer=ddp
# The teacher (frozen) initialises the student and its EMA target; export writes the target with an
# LCMScheduler (1-4 step inference).  module.prediction_type must be the teacher's.
defaults:
  - override /train_model: murre

task_name: lcm
module_class: murre.training.lcm.MurreLCMModule

module:
  lcm: {num_ddim_timesteps: 50, target_decay: 0.95, huber_c: 0.001}
  optimizer: {lr: 8.0e-6}
  ema: {enabled: false}
  pipeline_defaults: {default_denoising_steps: 1, default_ensemble_size: 5}
  validation: {num_inference_steps: 1, ensemble_size: 1}

trainer:
  max_steps: 10000
