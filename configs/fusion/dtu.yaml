# The paper's DTU route: consistency-checked point cloud only.
defaults:
  - default
  - _self_
method: points
points:
  min_consistent: 3
  num_neighbors: 10
  keep_all: true     # every consistent pixel (the DTU evaluation subsamples to its own 0.2 mm itself)
