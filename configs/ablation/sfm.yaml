# @package _global_
# SfM source (murre_paper.tex tab:ablation-sfm: COLMAP 0.645, DF-SfM LoFTR 0.853, DF-SfM DKM 0.842).
# Here the SfM is pycolmap; the variants pick its matcher.  The paper's detector-free matchers need weights
# this project cannot download: a variant names the value passed as recon.keys.sfm (default sfm.matcher);
# add variants for other SfM sources the reconstruction supports.
#   python scripts/evaluate.py ablation=sfm benchmark=replica data_root=DIR run=true
ablation:
  name: sfm
  table: ablation-sfm
  variant: colmap
  variants:
    colmap: {sfm: exhaustive}
    colmap_sequential: {sfm: sequential}
work_name: murre_${ablation.variant}
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      ablation.variant: colmap,colmap_sequential
  sweep:
    dir: multirun/eval_${benchmark.name}_${ablation.name}/${now:%Y-%m-%d_%H-%M-%S}
  callbacks:
    ablation_table:
      _target_: murre.evaluation.hydra_callbacks.AblationTable
      name: ${ablation.name}
