# Quick previews and tests: coarse voxels, point fusion on every 2nd pixel.
defaults:
  - default
  - _self_
tsdf:
  voxel_divisions: 128
points:
  stride: 2
