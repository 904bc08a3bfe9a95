# murre.evaluation.scene.EvaluationOptions: ground truth is found in the scene folder (docs/reconstruct.md)
enabled: true
gt_mesh: null              # default: SCENE/gt_mesh.ply | SCENE/gt/mesh.ply
gt_depth_dir: null         # default: SCENE/gt/depth | SCENE/depth (<name>.npy / <stem>.npy / 16-bit .png)
gt_depth_scale: 0.001      # 16-bit PNG GT depth: scene units per unit (mm -> m)
gt_cameras: null           # default: SCENE/sparse_gt/0 | SCENE/gt/sparse (needed when poses were unknown)
thresholds: []             # F-score thresholds in GT units; empty: threshold_fraction x GT mesh diagonal
threshold_fraction: 0.005
num_samples: 300000        # surface samples per mesh
crop_to_gt_bbox: true
crop_margin: null          # GT units; null: the largest threshold
gt_visibility: true        # ignore GT surface no GT depth map sees (when GT depth + cameras exist)
visibility_tolerance: 0.02
max_distance: null         # distances capped here before averaging (GT units); null: 10 x the largest threshold
seed: 0
