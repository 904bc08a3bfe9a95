# Your own scene folders (images/, depth/<stem>.npy GT planar depth, optional sparse/0 known cameras),
# one sub-folder per scene under paths.scenes; SfM runs once per scene (prepare: true).  With unknown
# poses the SfM scale is arbitrary: set gt_scale: median.
_target_: murre.datasets.datamodule.MurreDataModule
train:
  scenes:
    source:
      _target_: murre.datasets.scene_folder.SceneFolderSource
      root: ${paths.scenes}
      split_file: null
      name: scenes
      gt_scale: none
      sfm: {camera_model: PINHOLE}
val: {}
resolution: [384, 512]
batch_size: 8
val_batch_size: 4
num_workers: 4
augmentation: {hflip: 0.5, point_dropout: 0.5, point_dropout_range: [0.0, 0.7], min_points: 16}
conditioning: ${conditioning}
seed: ${seed}
prepare: true
