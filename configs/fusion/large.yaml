# Large scenes: fused in spatial chunks of at most max_memory_gb of voxels, points subsampled.
defaults:
  - default
  - _self_
tsdf:
  max_memory_gb: 2.0
points:
  stride: 2
  cache_size: 8
