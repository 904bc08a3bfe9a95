# 3D Ken Burns: 512x512 centre-cropped to 384x512; cameras and points from a full SfM run per sequence
# (scripts/prepare_training_data.py); GT depth brought to the SfM scale per view (median ratio).
_target_: murre.datasets.datamodule.MurreDataModule
train:
  kenburns:
    source:
      _target_: murre.datasets.kenburns.KenBurnsSource
      root: ${paths.kenburns}
      prepared_root: ${paths.prepared_dir}/kenburns
      split_file: ${paths.splits_dir}/kenburns_train.txt
      min_registered_fraction: 0.5
      sfm: {}
val: {}
resolution: [384, 512]
batch_size: 16
val_batch_size: 4
num_workers: 8
augmentation: {hflip: 0.5, point_dropout: 0.5, point_dropout_range: [0.0, 0.7], min_points: 16}
conditioning: ${conditioning}
seed: ${seed}
prepare: false
pin_memory: true
persistent_workers: true
