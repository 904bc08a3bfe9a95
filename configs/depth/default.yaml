# murre.reconstruct.DepthOptions
source: auto          # auto: Murre when model.checkpoint is set, else the KNN baseline | murre | baseline
num_processes: 1      # > 1 without a launcher: views split across spawned processes (one GPU each when there are GPUs)
min_points: 10        # views with fewer SfM points get no depth (logged, shown in the report)
max_resolution: 2048  # longer side of a depth map (px): larger images are downscaled first (logged); 0: no cap
barrier_timeout_s: 21600  # several processes: how long one waits for the others (rank 0's SfM, the slowest share); then one-line error
baseline:             # murre.baseline.BaselineOptions (the source without a checkpoint)
  k: 3                          # KNN densification neighbours (the release's k; 0: sparse depth only)
  max_reprojection_error: null  # px; drop worse SfM points
  min_track_length: null        # drop SfM points seen in fewer images
  min_points: 10                # (overridden by depth.min_points)
  max_depth: null               # clip the sparse depth before normalisation (SfM units)
  keep_near_outliers: false     # keep points at or below d_min = 0.8 x P2 (the release drops them)
  uncertainty: knn_spread       # none | knn_spread (weighted std of the k neighbours' depths)
