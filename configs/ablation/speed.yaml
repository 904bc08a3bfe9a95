# @package _global_
# Speed/quality trade-off (murre_paper.tex tab:ablation-speed; Replica in the paper, any benchmark here):
#   python scripts/evaluate.py ablation=speed benchmark=replica data_root=DIR run=true
# One Hydra job per variant; each reconstructs into <scene>/murre_<variant> and writes results.json with the
# mean seconds per view (depth/<name>.json timings); the sweep's ablation.md/.csv/.png compare with the paper.
ablation:
  name: speed
  table: ablation-speed
  variant: s10_e5_ransac
  checkpoints:
    base: ${oc.env:MURRE_CHECKPOINT,???}      # the 10-step DDIM checkpoint
    lcm: ${oc.env:MURRE_LCM_CHECKPOINT,???}   # the LCM-distilled checkpoint (1 step)
  variants:
    s10_e5_ransac: {model: {num_inference_steps: 10, ensemble_size: 5, alignment: ransac, scheduler: ddim, checkpoint: "${ablation.checkpoints.base}"}}
    s10_e1_ransac: {model: {num_inference_steps: 10, ensemble_size: 1, alignment: ransac, scheduler: ddim, checkpoint: "${ablation.checkpoints.base}"}}
    s1_e5_ransac: {model: {num_inference_steps: 1, ensemble_size: 5, alignment: ransac, scheduler: lcm, checkpoint: "${ablation.checkpoints.lcm}"}}
    s1_e1_ransac: {model: {num_inference_steps: 1, ensemble_size: 1, alignment: ransac, scheduler: lcm, checkpoint: "${ablation.checkpoints.lcm}"}}
    s1_e1_lstsq: {model: {num_inference_steps: 1, ensemble_size: 1, alignment: least_squares, scheduler: lcm, checkpoint: "${ablation.checkpoints.lcm}"}}
    s1_e1_none: {model: {num_inference_steps: 1, ensemble_size: 1, alignment: none, scheduler: lcm, checkpoint: "${ablation.checkpoints.lcm}"}}
work_name: murre_${ablation.variant}
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      ablation.variant: s10_e5_ransac,s10_e1_ransac,s1_e5_ransac,s1_e1_ransac,s1_e1_lstsq,s1_e1_none
  sweep:
    dir: multirun/eval_${benchmark.name}_${ablation.name}/${now:%Y-%m-%d_%H-%M-%S}
  callbacks:
    ablation_table:
      _target_: murre.benchmarks.hydra_callbacks.AblationTable
      name: ${ablation.name}
