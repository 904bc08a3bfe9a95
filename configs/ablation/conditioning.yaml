# @package _global_
# Depth conditioning: KNN k in {0, 1, 3} x distance map on/off (murre_paper.tex tab:ablation-knn).
# Each variant needs a model trained with that conditioning (k and distance-map channel are fixed at
# training time): point ablation.checkpoints.<variant> at them (k3_dist is the released model).
#   python scripts/evaluate.py ablation=conditioning benchmark=replica data_root=DIR run=true \
#       ablation.checkpoints.k0_nodist=CKPT ...
ablation:
  name: conditioning
  table: ablation-knn
  variant: k3_dist
  checkpoints:
    k0_nodist: ???
    k0_dist: ???
    k1_nodist: ???
    k1_dist: ???
    k3_nodist: ???
    k3_dist: ${oc.env:MURRE_CHECKPOINT,???}
  variants:
    k0_nodist: {conditioning: {knn_k: 0, use_distance: false}, model: {checkpoint: "${ablation.checkpoints.k0_nodist}"}}
    k0_dist: {conditioning: {knn_k: 0, use_distance: true}, model: {checkpoint: "${ablation.checkpoints.k0_dist}"}}
    k1_nodist: {conditioning: {knn_k: 1, use_distance: false}, model: {checkpoint: "${ablation.checkpoints.k1_nodist}"}}
    k1_dist: {conditioning: {knn_k: 1, use_distance: true}, model: {checkpoint: "${ablation.checkpoints.k1_dist}"}}
    k3_nodist: {conditioning: {knn_k: 3, use_distance: false}, model: {checkpoint: "${ablation.checkpoints.k3_nodist}"}}
    k3_dist: {conditioning: {knn_k: 3, use_distance: true}, model: {checkpoint: "${ablation.checkpoints.k3_dist}"}}
work_name: murre_${ablation.variant}
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      ablation.variant: k0_nodist,k0_dist,k1_nodist,k1_dist,k3_nodist,k3_dist
  sweep:
    dir: multirun/eval_${benchmark.name}_${ablation.name}/${now:%Y-%m-%d_%H-%M-%S}
  callbacks:
    ablation_table:
      _target_: murre.benchmarks.hydra_callbacks.AblationTable
      name: ${ablation.name}
