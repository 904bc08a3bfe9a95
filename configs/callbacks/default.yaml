model_checkpoint:
  _target_: pytorch_lightning.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "step{step:08d}"
  auto_insert_metric_name: false
  every_n_train_steps: 1000
  save_last: true
  save_top_k: -1
  save_on_train_epoch_end: false
lr_monitor:
  _target_: pytorch_lightning.callbacks.LearningRateMonitor
  logging_interval: step
throughput:
  _target_: murre.training.callbacks.ThroughputMonitor
  log_every_n_steps: 50
