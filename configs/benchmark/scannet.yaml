# ScanNet, 4 scenes; F-score at 5 cm (murre_paper.tex tab:scannet-all; eval_protocols.md section 5).
name: scannet
metric: fscore
unit: fraction
higher_is_better: true
scenes: ["0050_00", "0084_00", "0580_00", "0616_00"]
paper_columns: [Murre, MonoSDF, Depth-Anything v2]
gt:
  manhattan: "{scene_dir}/gt.obj"                      # Manhattan-SDF data/scannet/<scene>/gt.obj (world)
  monosdf: "{gt_root}/GTmesh_lowres/{scene}.obj"       # MonoSDF's GT (world); {gt_root} = gt_root or data_root
geometry: mesh
protocol:
  preset: manhattan         # manhattan (data_root/<scene>: images/, pose/, intrinsic.txt, gt.obj) | monosdf (data_root/scan<k>)
  mesh_space: normalized    # normalized (manhattan: world = x / scale + offset; monosdf: scale_mat_0) | world (metres)
  refuse: true              # re-render at the test views and TSDF-fuse (both references do)
  voxel: null               # null = preset (manhattan 0.04 m, fused at 0.04*scale normalised; monosdf 0.01 m)
  depth_trunc: null         # null = preset (5.0 in the fusion frame)
  cull_backfaces: true      # as pyrender (the reference renderer); needs triangles facing the cameras (murre's TSDF meshes do)
  flip_faces: false         # reverse the triangle winding before rendering (for meshes wound away from the cameras)
  znear: 0.05               # pyrender's clipping planes, in the units of the frame rendered in (manhattan: normalised)
  zfar: 100.0
  threshold: 0.05
  down_sample: 0.02         # voxel down-sampling of the vertices before the distances
  monosdf_frame_stride: 10
  monosdf_size: [1296, 968]
prepare:
  view_stride: 1            # manhattan images/ already hold every 10th frame
  link_mode: link
recon_overrides: []
reference:                  # the reference evaluation code's values (Manhattan-SDF / MonoSDF scannet_eval); others are departures
  benchmark.protocol.refuse: true
  benchmark.protocol.voxel: null
  benchmark.protocol.depth_trunc: null
  benchmark.protocol.cull_backfaces: true
  benchmark.protocol.flip_faces: false
  benchmark.protocol.znear: 0.05
  benchmark.protocol.zfar: 100.0
  benchmark.protocol.threshold: 0.05
  benchmark.protocol.down_sample: 0.02
  benchmark.protocol.monosdf_frame_stride: 10
  benchmark.protocol.monosdf_size: [1296, 968]
open_choices:
  benchmark.protocol.preset: "Murre's EVAL.md points to Manhattan-SDF while the paper text says 'following MonoSDF'"
  benchmark.protocol.refuse: "whether Murre's TSDF mesh was re-fused at the test views before scoring is unspecified"
  benchmark.prepare.view_stride: "how many views Murre fused per scene is unspecified"
