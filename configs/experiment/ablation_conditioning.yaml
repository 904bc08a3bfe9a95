# @package _global_
# The conditioning ablation's training runs (paper, supplementary): k in {0, 1, 3} x distance map on/off,
# each with the paper's recipe.  Run as a Hydra multirun (one job per variant, 6 checkpoints):
#   python scripts/train.py -m experiment=ablation_conditioning
# then score them with: python scripts/evaluate.py -m ablation=conditioning ablation.checkpoints.k0_nodist=...
defaults:
  - paper

task_name: ablation_conditioning_k${conditioning.knn_k}_dist${conditioning.use_distance}

hydra:
  sweeper:
    params:
      conditioning.knn_k: 0,1,3
      conditioning.use_distance: true,false
