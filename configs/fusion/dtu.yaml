# The paper's DTU route: consistency-checked point cloud only.
defaults:
  - default
  - _self_
method: points
points:
  min_consistent: 3
  num_neighbors: 10
