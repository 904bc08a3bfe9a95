# python scripts/reconstruct.py SCENE_DIR [key=value ...]      (docs/reconstruct.md)
#   images -> SfM -> sparse depth -> depth (+ alignment) -> fusion -> evaluation -> report, cached in work_dir
# Schema and defaults: murre.reconstruct.RunOptions (registered as reconstruct_schema; the groups' `default`
# options are their dataclasses, murre.reconstruct.GROUP_SCHEMAS); this file holds only what differs.
#   work_dir (null: <scene>/murre), force (stages to recompute: sfm, depth, fusion, evaluation, report, or
#   [all]), progress, deterministic (true: byte-identical reruns; one SfM thread, deterministic torch),
#   conditioning.{knn_k, use_distance, max_depth, keep_near_outliers} (murre.depth.conditioning.ConditioningConfig;
#   null: the checkpoint's own, the release's for the baseline).  Paths given on the command line (scene,
#   work_dir, model.checkpoint, evaluation.gt_*) are taken verbatim, never interpolated.
defaults:
  - reconstruct_schema
  - _self_
  - sfm: default
  - depth: default
  - fusion: default
  - evaluation: default
  - report: default
  - model: murre                  # configs/model/ (the depth model); model.checkpoint=PATH runs Murre
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none

# scene: the scene folder (images/ [+ sparse/0]); the positional argument of the script (RunOptions.scene)

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
