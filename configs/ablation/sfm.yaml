# @package _global_
# SfM source (murre_paper.tex tab:ablation-sfm: COLMAP 0.645, DF-SfM LoFTR 0.853, DF-SfM DKM 0.842).
# Here the SfM is pycolmap; the variants pick its matcher (sfm.matcher): SIFT (colmap, colmap_sequential) or
# the detector-free dense matcher for known cameras (dense: rectified SGBM, no learned weights).  LoFTR (the paper's DF-SfM matcher) needs its weights on disk; run it
# outside the sweep with recon.settings.sfm.matcher=loftr "recon.overrides=[sfm.loftr.weights=/models/loftr]".
#   python scripts/evaluate.py ablation=sfm benchmark=replica data_root=DIR run=true
ablation:
  name: sfm
  table: ablation-sfm
  variant: colmap
  variants:
    colmap: {sfm: {matcher: exhaustive}}
    colmap_sequential: {sfm: {matcher: sequential}}
    dense: {sfm: {matcher: dense}}
work_name: murre_${ablation.variant}
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      ablation.variant: colmap,colmap_sequential,dense
  sweep:
    dir: multirun/eval_${benchmark.name}_${ablation.name}/${now:%Y-%m-%d_%H-%M-%S}
  callbacks:
    ablation_table:
      _target_: murre.benchmarks.hydra_callbacks.AblationTable
      name: ${ablation.name}
