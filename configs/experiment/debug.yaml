# @package _global_
# A few steps on CPU with tiny random models and two small synthetic scenes: python scripts/train.py experiment=debug
task_name: debug

data:
  train:
    synthetic:
      source: {split_file: "${paths.splits_dir}/debug_train.txt", width: 128, height: 96, num_views: 6}
  val:
    synthetic_val:
      source: {split_file: "${paths.splits_dir}/debug_val.txt"}
      max_frames: 2
  resolution: [48, 64]
  batch_size: 2
  val_batch_size: 2
  min_points: 4
  augmentation: {min_points: 4}

trainer:
  max_steps: 4
  val_check_interval: 2
  limit_val_batches: 1
  log_every_n_steps: 1
  enable_model_summary: false
  enable_progress_bar: false

module:
  optimizer: {lr: 1.0e-4}
  validation: {num_inference_steps: 2, num_images: 1}

callbacks:
  model_checkpoint:
    every_n_train_steps: 2
  throughput:
    log_every_n_steps: 1
