# murre.reconstruct.FusionOptions
method: both               # both | tsdf (mesh.ply) | points (points.ply)
neighbors: shared_points   # point fusion neighbours: shared_points (SfM covisibility) | distance
max_resolution: 2048       # depth maps with a longer side above this are read downscaled (logged); 0: no cap
tsdf:                      # murre.fusion.tsdf.TsdfOptions (sizes in scene units or derived from the extent)
  voxel_size: null             # scene units; null: robust SfM-point diagonal / voxel_divisions
  voxel_divisions: 512         # the release's res / 512
  min_voxel_footprint: 1.0     # derived voxel >= this x pixel footprint at the median camera distance
  trunc_voxels: 4.0            # truncation distance in voxels
  depth_max: null              # scene units; null: depth_max_factor x scene diagonal
  depth_max_factor: 1.0
  block_resolution: 16
  weight_threshold: 1.5        # marching cubes uses voxels with (weighted) view count > this
  uncertainty_weights: true    # per-pixel weights 1 / (1 + (u / (scale x truncation))^2) from the uncertainty maps
  uncertainty_scale: 0.5
  min_pixel_weight: 0.05
  floater_min_weight: 3.0      # floater removal: weight below this although ...
  floater_min_views: 3         # ... seen by more than this many views (0 weight disables)
  floater_occlusion: true      # a view seeing the vertex behind its own depth does not count
  min_component_triangles: 0   # drop connected components with fewer triangles
  device: auto                 # auto (CUDA:0 if Open3D has CUDA) | cpu | cuda | cuda:N
  max_blocks: null             # voxel blocks per spatial chunk; null: from max_memory_gb
  max_memory_gb: 4.0
points:                    # murre.fusion.points.PointFusionOptions
  num_neighbors: 8
  min_consistent: 2            # keep a pixel that >= this many neighbour views agree with
  max_reprojection_px: 1.0
  max_relative_depth: 0.01
  depth_max: null
  depth_max_factor: 1.0
  stride: 1
  average: true
  cache_size: 16
  keep_all: false              # false: one point per voxel (the mean), voxel = voxel_size
  voxel_size: null             # scene units; null: the TSDF voxel
