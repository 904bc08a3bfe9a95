# ScanNet, 4 scenes; F-score at 5 cm (murre_paper.tex tab:scannet-all; eval_protocols.md section 5).
name: scannet
metric: fscore
unit: ""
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
  cull_backfaces: false     # pyrender (the reference renderer) culls back faces; depends on the mesh's winding
  threshold: 0.05
  down_sample: 0.02         # voxel down-sampling of the vertices before the distances
  monosdf_frame_stride: 10
  monosdf_size: [1296, 968]
prepare:
  view_stride: 1            # manhattan images/ already hold every 10th frame
  link_mode: link
recon_overrides: []
open_choices:
  benchmark.protocol.preset: "Murre's EVAL.md points to Manhattan-SDF while the paper text says 'following MonoSDF'"
  benchmark.protocol.refuse: "whether Murre's TSDF mesh was re-fused at the test views before scoring is unspecified"
  benchmark.protocol.cull_backfaces: "pyrender's back-face culling interacts with the mesh's triangle winding (a derived repo inverts meshes first)"
  benchmark.prepare.view_stride: "how many views Murre fused per scene is unspecified"
