# @package _global_
# The paper's recipe (Murre, CVPR 2025, sec. 4.1): Hypersim + 3D Ken Burns at 384x512, frozen VAE, the SD2
# UNet fine-tuned with the 13-channel conv_in, epsilon prediction, Adam lr 3e-5, effective batch 128 =
# 16 per GPU x 1 accumulation x 8 GPUs, 50 epochs, bf16 mixed precision, 8-GPU DDP.
#   python scripts/train.py experiment=paper paths.sd2=/models/stable-diffusion-2 \
#       paths.hypersim=/data/hypersim paths.kenburns=/data/3d-ken-burns
# Fewer GPUs keep the effective batch: trainer.devices=4 -> accumulation 2 (derived, see trainer/default.yaml).
defaults:
  - override /train_model: sd2
  - override /data: paper
  - override /trainer: ddp
  - override /callbacks: default
  - override /logger: tensorboard

task_name: paper
effective_batch_size: 128

data:
  resolution: [384, 512]
  batch_size: 16
  num_workers: 8

trainer:
  devices: 8
  precision: bf16-mixed
  max_epochs: 50
  max_steps: -1
  val_check_interval: 2000
  log_every_n_steps: 50

module:
  prediction_type: epsilon
  optimizer: {_target_: torch.optim.Adam, lr: 3.0e-5, betas: [0.9, 0.999], eps: 1.0e-8, weight_decay: 0.0}
  lr_scheduler: {name: constant, warmup_steps: 0}
  ema: {enabled: false}           # the paper does not use (or mention) an EMA
  gradient_checkpointing: false   # set true if 16 samples/GPU do not fit (~30% slower)
  frozen_dtype: bf16
  validation: {num_inference_steps: 10, ensemble_size: 1, num_images: 4}

callbacks:
  model_checkpoint:
    every_n_train_steps: 2000
