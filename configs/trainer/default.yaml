# pytorch_lightning.Trainer.  The data module samples its own batches (one source per batch, rank-aware,
# resumable), so Lightning must not insert a DistributedSampler: use_distributed_sampler=false.
_target_: pytorch_lightning.Trainer
default_root_dir: ${paths.output_dir}
accelerator: cpu
devices: 1
num_nodes: 1
strategy: auto
precision: 32-true
max_epochs: -1
max_steps: 1000
max_time: null                  # e.g. "00:00:10:00" (DD:HH:MM:SS)
accumulate_grad_batches: ${murre_accum:${effective_batch_size},${data.batch_size},${trainer.devices},${trainer.num_nodes}}
gradient_clip_val: null
val_check_interval: 500         # optimizer-independent: every N training batches
check_val_every_n_epoch: null
limit_val_batches: null
num_sanity_val_steps: 0
log_every_n_steps: 10
use_distributed_sampler: false
deterministic: false
benchmark: false
enable_progress_bar: true
enable_model_summary: true
