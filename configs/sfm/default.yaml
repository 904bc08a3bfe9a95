# murre.sfm.SfmOptions: every field, same names and defaults (tests/test_reconstruct.py checks it).
matcher: auto                  # auto | exhaustive | sequential | spatial (SIFT) | dense | loftr (known cameras)
mapper: incremental            # incremental | global (unknown poses only)
camera_model: SIMPLE_RADIAL    # COLMAP model for images without known cameras
camera_mode: auto              # auto | single | per_folder | per_image
# SIFT, auto = sized to the image count: known poses and <= 5 images get 32768 features, affine shape +
# domain-size pooling and a ratio test of 0.9; everything else 8192 plain SIFT features and 0.8
max_num_features: auto
affine_shape: auto
max_ratio: auto
max_image_size: 3200
sequential_overlap: 10
spatial_max_neighbors: 20
min_num_matches: 15
abs_pose_min_num_inliers: 15
use_known_poses: true          # triangulate from SCENE/sparse/0 when it exists
guided_matching: false         # SIFT + RANSAC verification: match again along the estimated epipolar geometry
max_epipolar_error: 4.0        # SIFT: verification inlier threshold (px)
verification: auto             # SIFT: ransac | known_poses (epipolar check against the known cameras) | auto
two_view_tracks: true          # known poses: keep points seen by two images (COLMAP drops them by default)
min_triangulation_angle: 5.0   # known poses: smallest angle between a point's rays (deg; COLMAP: 1.5)
undistort: true
seed: 0
num_threads: -1
dense:                         # matcher=dense: rectified stereo (SGBM, left-right checked); pairs also for loftr
  num_neighbors: 4             # views paired with each view
  min_angle_deg: 2.0           # triangulation angle of a usable pair (at the views' fixation depth)
  max_angle_deg: 40.0
  target_angle_deg: 10.0       # pairs ranked by |log(angle / target)|
  max_view_angle_deg: 60.0     # max angle between the optical axes
  grid_step: 0                 # keypoint grid spacing (px); 0 = auto: max(2, round(longest side / 80))
  max_image_size: 1024         # longest side of the rectified images
  block_size: 5
  uniqueness_ratio: 10
  lr_max_diff: 1.0             # left-right check (rectified px)
  max_disparity_spread: 1.0    # no interpolation across disparity jumps larger than this
  max_error: 2.0               # known-pose verification: max epipolar error (px)
loftr:                         # matcher=loftr (kornia LoFTR; pip install kornia)
  weights: null                # local folder or file with LoFTR weights; never downloaded
  max_image_size: 640
  min_confidence: 0.2
  device: cpu
