# Multi-GPU / multi-node DDP (NCCL).  Single node: python scripts/train.py trainer=ddp trainer.devices=8.
# SLURM: srun python scripts/train.py trainer=ddp trainer.num_nodes=N (Lightning picks the SLURM
# environment up: ranks, master address and port come from SLURM_* variables).
defaults:
  - default
accelerator: gpu
devices: 8
precision: bf16-mixed
strategy:
  _target_: murre.training.config.ddp_strategy
  timeout_s: 1800
  find_unused_parameters: false
  gradient_as_bucket_view: true
