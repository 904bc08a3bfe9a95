# murre.sfm.SfmOptions: every field, same names and defaults (tests/test_reconstruct.py checks it).
matcher: auto                  # auto | exhaustive | sequential | spatial
mapper: incremental            # incremental | global (unknown poses only)
camera_model: SIMPLE_RADIAL    # COLMAP model for images without known cameras
camera_mode: auto              # auto | single | per_folder | per_image
max_num_features: 8192
max_image_size: 3200
sequential_overlap: 10
spatial_max_neighbors: 20
min_num_matches: 15
abs_pose_min_num_inliers: 15
use_known_poses: true          # triangulate from SCENE/sparse/0 when it exists
undistort: true
seed: 0
num_threads: -1
