# @package _global_
# Latent consistency distillation (the paper's supplementary) of a trained Murre checkpoint folder:
#   MURRE_CHECKPOINT=/models/murre-mine python scripts/train.py experiment=lcm data=paper trainer=ddp
# The teacher (frozen) initialises the student and its EMA target; export writes the target with an
# LCMScheduler (1-4 step inference; the exported default: 1 step, module/lcm = murre.training.config.
# LcmModuleOptions).  module.prediction_type must be the teacher's.
defaults:
  - override /train_model: murre
  - override /module: lcm

task_name: lcm

module:
  optimizer: {lr: 8.0e-6}

trainer:
  max_steps: 10000
