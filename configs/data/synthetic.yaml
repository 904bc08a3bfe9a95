# Scenes from murre.scene.synthetic, rendered and triangulated on first use (prepare: true; cached under
# paths.data_dir).  Split files: data/splits/<name>_{train,val}.txt, one "<room|object> <seed>" per line.
_target_: murre.datasets.datamodule.MurreDataModule
train:
  synthetic:
    source:
      _target_: murre.datasets.synthetic.SyntheticSource
      root: ${paths.data_dir}/synthetic/${data.train.synthetic.source.width}x${data.train.synthetic.source.height}_v${data.train.synthetic.source.num_views}
      split_file: ${paths.splits_dir}/tiny_synthetic_train.txt
      name: synthetic
      width: 256
      height: 192
      num_views: 8
      generator: {arc_deg: 120.0}   # cameras on a 120 degree arc: neighbouring views overlap, so SfM finds points
      sfm: {}
val:
  synthetic_val:
    source:
      _target_: murre.datasets.synthetic.SyntheticSource
      root: ${data.train.synthetic.source.root}
      split_file: ${paths.splits_dir}/tiny_synthetic_val.txt
      name: synthetic_val
      width: ${data.train.synthetic.source.width}
      height: ${data.train.synthetic.source.height}
      num_views: ${data.train.synthetic.source.num_views}
      generator: ${data.train.synthetic.source.generator}
      sfm: ${data.train.synthetic.source.sfm}
resolution: [96, 128]
batch_size: 8
val_batch_size: 8
num_workers: 0
batches_per_epoch: null
augmentation: {hflip: 0.5, point_dropout: 0.5, point_dropout_range: [0.0, 0.7], min_points: 16, random_crop: false,
               brightness: 0.0, contrast: 0.0}
conditioning: ${conditioning}
seed: ${seed}
prepare: true
min_points: 8
