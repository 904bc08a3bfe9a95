# The paper's mixture: Hypersim (56,077 frames) + 3D Ken Burns (30,309 frames), both at 384x512.  One batch
# comes from one dataset; the dataset is drawn with these probabilities (the frame-count ratio; the paper
# does not give one).  Validation on a fixed subset of Hypersim's official val split.
defaults:
  - hypersim
  - _self_
train:
  hypersim:
    probability: 0.649
  kenburns:
    source:
      _target_: murre.datasets.kenburns.KenBurnsSource
      root: ${paths.kenburns}
      prepared_root: ${paths.prepared_dir}/kenburns
      split_file: ${paths.splits_dir}/kenburns_train.txt
      min_registered_fraction: 0.5
      sfm: {}
    probability: 0.351
