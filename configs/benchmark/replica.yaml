# Replica, 3 test scenes; F-score at 5 cm (murre_paper.tex tab:replica-all; eval_protocols.md section 4).
name: replica
metric: fscore
unit: fraction
higher_is_better: true
scenes: [room_1, office_0, office_2]   # the paper's list; any of data/benchmarks/replica_scenes.csv
paper_columns: [Murre, MonoSDF, IGEV-MVS]
gt: "{gt_root}/cull_GTmesh/{gt_name}.ply"   # {gt_root} = gt_root or data_root
geometry: mesh
protocol:
  mesh_space: world         # world (metres, traj.txt frame) | normalized (MonoSDF frame: scale_mat_0 of cameras.npz)
  camera: [1200, 680, 600.0, 600.0, 599.5, 339.5]   # W H fx fy cx cy of the culling frusta (NICE-SLAM)
  traj_file: traj.txt
  cull: true                # frustum culling with every pose of traj.txt
  obb_enlarge: 1.05         # crop to the GT's oriented bounding box enlarged 5 %
  obb_method: trimesh       # trimesh (trimesh.bounds.oriented_bounds, the reference) | minimal_approx (Open3D) | pca | aabb
  n_samples: 200000
  threshold: 0.05
  normals: false            # also normal consistency (not reported by Murre)
prepare:
  images: monosdf           # monosdf (scan<k>/*_rgb.png crops + cameras.npz) | nice_slam (full-res results/frame*.jpg + traj.txt)
  source_size: [1200, 680]  # cameras.npz calibration resolution (monosdf crops)
  nice_slam_root: "{data_root}/nice_slam"   # <root>/<room0..>/results, traj.txt (prepare.images=nice_slam)
  view_stride: 1
  link_mode: link
recon_overrides: []
reference:                  # the reference evaluation code's values (MonoSDF replica_eval / NICE-SLAM); others are departures
  benchmark.protocol.camera: [1200, 680, 600.0, 600.0, 599.5, 339.5]
  benchmark.protocol.cull: true
  benchmark.protocol.obb_enlarge: 1.05
  benchmark.protocol.obb_method: trimesh
  benchmark.protocol.n_samples: 200000
  benchmark.protocol.threshold: 0.05
open_choices:
  benchmark.prepare.images: "which frames / resolution Murre used per scene is unspecified (its code hard-codes 1200x680, suggesting full-resolution NICE-SLAM frames)"
  benchmark.prepare.view_stride: "how many views Murre fused per scene is unspecified"
  benchmark.scenes: "Murre's test split (room_1, office_0, office_2) differs from MonoSDF's commented code (office0, office2, office3)"
  seed: "the reference samples 200k surface points unseeded; ours is seeded"
