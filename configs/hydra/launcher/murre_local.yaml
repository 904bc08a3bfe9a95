# submitit's local executor: every sweep job in its own process on this machine (same files as SLURM's, so a
# sweep can be tried here before it goes to the cluster):
#   python scripts/evaluate.py -m benchmark=waymo data_root=DIR scenes=3,5 hydra/launcher=murre_local
# The plugin's own `hydra/launcher=submitit_local` works too (its defaults: 1 node, 1 task, no CPU/memory request).
defaults:
  - submitit_local

timeout_min: 240
gpus_per_node: 0          # set to 1 to give each job one of this machine's GPUs (CUDA_VISIBLE_DEVICES)
name: murre_${benchmark.name}
