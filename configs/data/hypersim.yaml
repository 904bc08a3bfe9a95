# Hypersim from its HDF5 files (tone-mapped on the fly), 768x1024 -> 384x512; sparse points triangulated
# from the provided cameras by scripts/prepare_training_data.py (prepare: false here: too long for a
# training job; run the script first).
_target_: murre.datasets.datamodule.MurreDataModule
train:
  hypersim:
    source:
      _target_: murre.datasets.hypersim.HypersimSource
      root: ${paths.hypersim}
      prepared_root: ${paths.prepared_dir}/hypersim
      split_file: ${paths.splits_dir}/hypersim_train.txt
      sfm: {}
val:
  hypersim_val:
    source:
      _target_: murre.datasets.hypersim.HypersimSource
      root: ${paths.hypersim}
      prepared_root: ${paths.prepared_dir}/hypersim
      split_file: ${paths.splits_dir}/hypersim_val.txt
      name: hypersim_val
      sfm: {}
    frame_stride: 50
    max_frames: 64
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
