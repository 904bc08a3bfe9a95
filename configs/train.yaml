# Murre training: python scripts/train.py [experiment=paper|tiny_synthetic|debug] [group=option] [key=value]
# Groups: paths, train_model (-> cfg.model), data, trainer, conditioning, module (default | lcm), callbacks,
# logger, vae_fit / teacher / distillation_report (null | default), experiment. See docs/training.md.  Schema and defaults: murre.training.config (every default is
# written there once; this file and configs/experiment/ hold only what differs).  Paths given on the command
# line (ckpt_path, paths.*, model.path, ...) are taken verbatim, never interpolated.
defaults:
  - train_schema                # the top level's keys and defaults: murre.training.config.TrainOptions
  - paths: default
  - train_model: tiny
  - data: synthetic
  - trainer: cpu
  - conditioning: default       # the schema node (no configs/conditioning/ folder): the release's conditioning
  - module: default             # the schema node: murre.training.config.ModuleOptions (lcm: LcmModuleOptions)
  - callbacks: default
  - logger: tensorboard
  - vae_fit: null               # optional stages (schema nodes, murre.training.config.STAGE_SCHEMAS): null = off,
  - teacher: null               # default = on (an experiment selects it: override /teacher: default, then its values)
  - distillation_report: null
  - _self_
  - experiment: null

report_file: ${paths.output_dir}/metrics.json

# conditioning (murre.depth.conditioning.RELEASE: knn_k 3, use_distance true, max_depth null, keep_near_outliers
# false): one setting, shared by the data (training samples) and the exported pipeline (inference); override
# e.g. conditioning.knn_k=1.
module:                         # murre.training.config.ModuleOptions: optimizer, lr_scheduler, ema, validation, ...
  conditioning: ${conditioning}
  seed: ${seed}
  nonfinite_checkpoint_dir: ${paths.output_dir}/checkpoints

hydra:
  run:
    dir: ${paths.log_dir}/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: ${paths.log_dir}/${task_name}/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
