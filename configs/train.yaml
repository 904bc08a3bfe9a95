# Murre training: python scripts/train.py [experiment=paper|tiny_synthetic|debug] [group=option] [key=value]
# Groups: paths, train_model (-> cfg.model), data, trainer, callbacks, logger, experiment. See docs/training.md.
defaults:
  - _self_
  - paths: default
  - train_model: tiny
  - data: synthetic
  - trainer: cpu
  - conditioning: default       # the schema node (no configs/conditioning/ folder): murre.depth.conditioning.ConditioningConfig
  - callbacks: default
  - logger: tensorboard
  - experiment: null

task_name: train
seed: 0
train: true                     # run trainer.fit
validate_before_training: false # score the untrained model first (the learning proof prints it)
validate_after_training: false
ckpt_path: null                 # resume: a Lightning checkpoint (optimizer, schedulers, step, RNG, data position)
threads: null                   # torch.set_num_threads (null: torch's default)
effective_batch_size: null      # null: no accumulation; else batch_size x accumulation x devices x nodes == this
report_file: ${paths.output_dir}/metrics.json
vae_fit: null                   # fit a stand-in VAE on the training data first (experiment=tiny_synthetic)
teacher: null                   # find or train the distillation teacher first (experiment=tiny_lcm)
distillation_report: null       # after training, score the student against its teacher (experiment=tiny_lcm)

# conditioning (group conditioning/default = murre.depth.conditioning.ConditioningConfig: knn_k, use_distance,
# max_depth, keep_near_outliers with their one default each): one setting, shared by the data (training
# samples) and the exported pipeline (inference); override e.g. conditioning.knn_k=1.

module_class: murre.training.module.MurreTrainingModule   # experiment=lcm: murre.training.lcm.MurreLCMModule
module:
  prediction_type: epsilon      # epsilon (paper) | v_prediction | sample; the target follows it
  optimizer: {_target_: torch.optim.Adam, lr: 3.0e-5, betas: [0.9, 0.999], eps: 1.0e-8, weight_decay: 0.0, fused: null}
  lr_scheduler: {name: constant, warmup_steps: 0, total_steps: 0, min_lr_ratio: 0.0}
  ema: {enabled: false, decay: 0.9999, start_step: 0, update_every: 1, warmup: true}
  gradient_checkpointing: false
  channels_last: false
  frozen_dtype: null            # cast the frozen VAE: null (keep) | bf16 | fp16
  loss_mask_threshold: 0.5      # a latent cell counts when >= this fraction of its pixels has valid GT
  conditioning: ${conditioning}
  validation: {num_inference_steps: 10, ensemble_size: 1, alignment: ransac, seed: 0, num_images: 4, use_ema: true}
  pipeline_defaults: {default_denoising_steps: 10, default_ensemble_size: 5, default_processing_resolution: 768,
                      default_alignment: ransac}
  seed: ${seed}
  check_finite: true
  nonfinite_checkpoint_dir: ${paths.output_dir}/checkpoints

hydra:
  run:
    dir: ${paths.log_dir}/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: ${paths.log_dir}/${task_name}/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
