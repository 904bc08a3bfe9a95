# Waymo, 32 static sequences (NOTR Static-32); depth RMSE vs LiDAR in m (murre_paper.tex tab:waymo-all;
# eval_protocols.md section 6). data_root = NOTR processed/training (one folder per 3-digit index).
name: waymo
metric: rmse
unit: m
higher_is_better: false
scenes: ["003", "019", "036", "069", "081", "126", "139", "140", "146", "148", "157", "181", "200", "204", "226", "232",
         "237", "241", "245", "246", "271", "297", "302", "312", "314", "362", "482", "495", "524", "527", "753", "780"]
paper_columns: [Murre, Metric3D, StreetSurf]
geometry: depth
protocol:
  cameras: [0, 1, 2]        # 0 FRONT, 1 FRONT_LEFT, 2 FRONT_RIGHT (StreetSurf paper's 3 frontal cameras)
  lasers: [0, 1, 2, 3, 4]   # all five LiDARs merged (StreetSurf's lidar_list); [0] = TOP only
  clip: 80.0                # the prediction is clipped to [0, 80] m
  gt_max_depth: null        # optional filter of the LiDAR depth (Murre's snippet has none)
  pixel: floor              # floor (Murre's int()) | round
  frame_range: all          # all | streetsurf (the frame ranges of StreetSurf's configs)
  missing_frames: error     # error | skip frames without a prediction
prepare:
  view_stride: 1
  camera_model: PINHOLE     # PINHOLE (distortion ignored, as EmerNeRF) | OPENCV
  link_mode: link
recon_overrides: []
reference:                  # Murre's EVAL.md snippet; other values are named as departures
  benchmark.protocol.clip: 80.0
  benchmark.protocol.gt_max_depth: null
open_choices:
  benchmark.protocol.cameras: "the cameras Murre evaluated are unspecified (StreetSurf's paper: 3 frontal, its later configs: 5)"
  benchmark.protocol.lasers: "all five LiDARs or TOP only is unspecified"
  benchmark.protocol.frame_range: "whether Murre applied StreetSurf's per-sequence frame ranges is unspecified"
  benchmark.protocol.gt_max_depth: "Murre clips only the prediction at 80 m; StreetSurf drops LiDAR beyond 80 m in training"
  benchmark.protocol.pixel: "LiDAR pixel assignment; Murre's get_sparse_depth truncates with int()"
  benchmark.prepare.camera_model: "lens distortion: ignored by EmerNeRF's loader"
