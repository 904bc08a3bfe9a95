# default callbacks + a check that all DDP replicas hold identical weights (written to replicas.json)
defaults:
  - default
replica_check:
  _target_: murre.training.callbacks.ReplicaConsistencyCheck
  every_n_steps: 1
  output: ${paths.output_dir}/replicas.json
  fail: true
