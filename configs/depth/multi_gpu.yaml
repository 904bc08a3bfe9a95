# Shard the views of the depth stage across processes: one per GPU (set num_processes to the GPU count).
defaults:
  - default
  - _self_
num_processes: 2
