# @package _global_
# The paper's recipe (Murre, CVPR 2025, sec. 4.1): Hypersim + 3D Ken Burns at 384x512 (data/paper.yaml), frozen
# VAE, the SD2 UNet fine-tuned with the 13-channel conv_in, epsilon prediction, Adam lr 3e-5, no EMA (the
# module's defaults), effective batch 128 = 16 per GPU x 1 accumulation x 8 GPUs (trainer/ddp.yaml), 50 epochs,
# bf16 mixed precision, 8-GPU DDP.  module.gradient_checkpointing=true if 16 samples/GPU do not fit (~30% slower).
#   python scripts/train.py experiment=paper paths.sd2=/models/stable-diffusion-2 \
#       paths.hypersim=/data/hypersim paths.kenburns=/data/3d-ken-burns
# Fewer GPUs keep the effective batch: trainer.devices=4 -> accumulation 2 (derived, see trainer/default.yaml).
defaults:
  - override /train_model: sd2
  - override /data: paper
  - override /trainer: ddp

task_name: paper
effective_batch_size: 128

trainer:
  max_epochs: 50
  max_steps: -1
  val_check_interval: 2000
  log_every_n_steps: 50

module:
  frozen_dtype: bf16

callbacks:
  model_checkpoint:
    every_n_train_steps: 2000
