# python scripts/reconstruct.py SCENE_DIR [key=value ...]      (docs/reconstruct.md)
#   images -> SfM -> sparse depth -> depth (+ alignment) -> fusion -> evaluation -> report, cached in work_dir
defaults:
  - _self_
  - sfm: default
  - depth: default
  - fusion: default
  - evaluation: default
  - report: default
  - model: murre                  # configs/model/ (the depth model); model.checkpoint=PATH runs Murre
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none

scene: ???            # the scene folder (images/ [+ sparse/0]); the positional argument of the script
work_dir: null        # outputs and caches; null: <scene>/murre
force: []             # stages to recompute: sfm, depth, fusion, evaluation, report, or [all]
progress: true        # progress bars
deterministic: false  # true: byte-identical reruns (one SfM thread, deterministic torch; slower SfM)
conditioning:         # murre.reconstruct.ConditioningOptions (null: the checkpoint's / baseline's own)
  knn_k: null
  distance_map: null
  keep_near_outliers: null

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
