# DTU, 15 scans, 3 views; Chamfer distance in mm (murre_paper.tex tab:dtu-all; eval_protocols.md section 3).
name: dtu
metric: chamfer
unit: mm
higher_is_better: false
scenes: [scan24, scan37, scan40, scan55, scan63, scan65, scan69, scan83, scan97, scan105, scan106, scan110, scan114, scan118, scan122]
paper_columns: [Murre, MonoSDF]
default_gt_root: "{data_root}/Offical_DTU_Dataset"   # ObsMask/, Points/stl/ (MonoSDF's dtu_eval layout)
geometry: points            # points (points.ply) | mesh (mesh.ply) | a file name inside the reconstruction folder
protocol:
  views: [25, 22, 28]       # 0-based indices into the sorted image list (PixelNeRF/RegNeRF 3-view split)
  mesh_space: normalized    # normalized (cameras.npz unit-sphere frame, world = scale_mat_0 @ x) | world (mm)
  cull: auto                # auto (the reference: meshes culled by the 12-px-dilated masks of all 49 cameras, point
                            # clouds scored as they are, as eval.py --mode pcd) | true | false (named as departures)
  mask_dilation: 12         # px, disk radius
  density: 0.2              # mm: mesh sampling and radius down-sampling
  patch: 60                 # mm: bounding-box margin (upper margin 2 x patch, as the reference)
  max_dist: 20              # mm: distances >= this are dropped from both means
prepare:                    # run=true: the murre scene of a scan
  images: auto              # auto (image/ if present) | full (image/, 1600x1200) | crops (MonoSDF 384x384 *_rgb.png)
  source_size: [1600, 1200] # the resolution cameras.npz is calibrated for (crops only)
  link_mode: link
# run=true: the reconstruction's DTU route (configs/fusion/dtu.yaml: consistency-checked point cloud only), with
# 3 views a pixel can agree with at most 2 others (min_consistent 1 here), and a depth cut-off well beyond the
# camera distance (the default, 1 x the SfM-point diagonal, is nearer than DTU's cameras); SfM points from the
# dense detector-free matcher triangulated from the known cameras (the paper's DF-SfM triangulation mode)
recon_overrides: [fusion=dtu, fusion.points.min_consistent=1, fusion.points.depth_max_factor=10, sfm.matcher=dense]
reference:                  # the reference evaluation code's values (MonoSDF dtu_eval); other values are named as departures
  benchmark.protocol.mask_dilation: 12
  benchmark.protocol.density: 0.2
  benchmark.protocol.patch: 60
  benchmark.protocol.max_dist: 20
open_choices:
  benchmark.geometry: "the paper does not say whether DTU was scored on a TSDF mesh or a fused point cloud; the DTU figure caption says depth maps were fused with Fusibile, so the default scores the fused point cloud (eval_protocols.md 3.4)"
  benchmark.protocol.mesh_space: "Murre's units / frame on DTU are unspecified (issue #27 unanswered); reconstructions of scenes prepared by run=true are in the normalised frame"
  benchmark.prepare.images: "Murre's DTU input resolution (processing_res) is unspecified; default: the full-resolution images"
  benchmark.recon_overrides: "Murre's DTU fusion parameters (Fusibile consistency, TSDF res, depth_max) are unspecified (issue #27); SfM: the paper triangulates DTU's known cameras with DF-SfM (LoFTR matches), whose weights cannot be downloaded here, so sfm.matcher=dense (rectified SGBM, left-right checked) stands in (sfm.matcher=loftr with sfm.loftr.weights=DIR where LoFTR weights exist locally)"
  seed: "the reference's down-sampling shuffle is unseeded; ours is seeded"
