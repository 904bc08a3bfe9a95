"""The benchmark harness's configuration: the schema of ``configs/evaluate.yaml`` (:class:`EvaluateOptions`) and
of each benchmark (:class:`DtuBenchmark`, :class:`ReplicaBenchmark`, :class:`ScannetBenchmark`,
:class:`WaymoBenchmark`), registered in Hydra's ConfigStore: ``evaluate_schema`` (the top level) and
``benchmark/<name>`` (each benchmark's protocol, its one place: ``benchmark=dtu`` selects it,
``benchmark.protocol.cull=false`` overrides one value).  Every value is written once, here; the YAML files
(evaluate.yaml, ablation/) hold only what differs.

:func:`evaluate_config` checks a composed config against the schema (unknown keys, wrong types: one line naming
the key) and gives the plain, complete mapping the harness and the benchmark modules read.

Importing :mod:`murre.benchmarks` registers the nodes (:func:`register_configs`), so any composition of
``evaluate.yaml`` after it (scripts/evaluate.py, tests) finds them."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from murre.core.errors import ConfigError
from murre.core.schema import build_options, schema_node, to_plain

__all__ = ["EvaluateOptions", "ReconOptions", "AblationOptions", "BenchmarkOptions", "DtuBenchmark",
           "ReplicaBenchmark", "ScannetBenchmark", "WaymoBenchmark", "BENCHMARK_SCHEMAS", "register_configs",
           "evaluate_config", "PATH_KEYS"]


# ------------------------------------------------------------------------------------------ the harness
@dataclass
class ReconOptions:
    """run=true: how the reconstruction (murre.reconstruct / scripts/reconstruct.py) is called."""

    mode: str = "api"  # api (murre.reconstruct.reconstruct, in this process) | subprocess (scripts/reconstruct.py)
    script: str = "scripts/reconstruct.py"
    scene_key: str = "scene"  # the override naming the scene folder
    work_key: str = "work_dir"  # the override naming the work (output) folder
    stream_output: bool = True  # show the reconstruction's log
    # the knobs ablations set, under configs/reconstruct.yaml's own keys (nested); null / absent: its default
    settings: dict = field(default_factory=dict)
    overrides: list = field(default_factory=list)  # extra raw overrides of configs/reconstruct.yaml


@dataclass
class AblationOptions:
    """An ablation sweep (configs/ablation/): one Hydra job per variant."""

    name: str = "ablation"
    table: str | None = None  # the paper's table (data/benchmarks/paper_ablations.csv)
    variant: str | None = None
    variants: dict = field(default_factory=dict)  # variant -> recon settings (configs/reconstruct.yaml's keys)
    checkpoints: dict | None = None


@dataclass
class EvaluateOptions:
    """The top level of configs/evaluate.yaml (``benchmark`` is the group's node, one of BENCHMARK_SCHEMAS)."""

    data_root: Any = "???"  # the benchmark's dataset folder (layouts: docs/evaluation.md); required
    gt_root: str | None = None  # ground truth when stored apart (DTU: the "MVS Data" folder); null: benchmark's
    run: bool = False  # true: prepare + reconstruct every scene before scoring
    scene_root: str | None = None  # murre scene folders <scene_root>/<scene> (evaluate.yaml: under work_dirs/)
    work_name: str = "murre"  # the reconstruction's work folder inside a scene folder
    # a scene's reconstruction: pred (a template; fields {scene_root} {scene} {work_name} {data_root} {benchmark}
    # {label} {pred_root}), else <pred_root>/<scene>, else <scene_root>/<scene>/<work_name> (where run=true writes)
    pred: str | None = None
    pred_root: str | None = None
    scenes: Any = None  # subset of benchmark.scenes (list or "a,b"); null: all
    seed: int = 0  # every random sampling is seeded from this
    out_dir: str | None = None  # tables (CSV, Markdown), results.json, plots (evaluate.yaml: the Hydra run folder)
    plots: bool = True
    missing: str = "error"  # error | skip: a scene without a reconstruction stops the run or is reported missing
    collect: str | None = None  # a sweep folder: only (re)write its ablation table
    recon: ReconOptions = field(default_factory=ReconOptions)
    ablation: AblationOptions | None = None
    benchmark: Any = None  # the benchmark group's node

    def validate(self) -> None:
        if self.missing not in ("error", "skip"):
            raise ConfigError(f"missing must be error or skip, got {self.missing!r}")
        if self.recon.mode not in ("api", "subprocess"):
            raise ConfigError(f"recon.mode must be api or subprocess, got {self.recon.mode!r}")


# ------------------------------------------------------------------------------------------ the benchmarks
@dataclass
class BenchmarkOptions:
    """What every benchmark has (its subclass sets the values and adds ``protocol`` / ``prepare``)."""

    name: str
    metric: str
    unit: str
    higher_is_better: bool
    scenes: list  # the paper's scene list
    paper_columns: list  # the paper's methods shown beside ours
    geometry: str  # mesh (mesh.ply) | points (points.ply) | depth | a file name in the reconstruction
    default_gt_root: str | None = None  # the GT folder when gt_root is not set ({data_root} template)
    recon_overrides: list = field(default_factory=list)  # run=true: the benchmark's overrides of reconstruct
    reference: dict = field(default_factory=dict)  # the reference code's values; other values are departures
    open_choices: dict = field(default_factory=dict)  # key -> why the paper leaves it open


def _dtu_scenes() -> list:
    return ["scan24", "scan37", "scan40", "scan55", "scan63", "scan65", "scan69", "scan83", "scan97", "scan105",
            "scan106", "scan110", "scan114", "scan118", "scan122"]


@dataclass
class DtuProtocol:
    views: list = field(default_factory=lambda: [25, 22, 28])  # 0-based indices into the sorted image list (3-view split)
    mesh_space: str = "normalized"  # normalized (cameras.npz unit-sphere frame, world = scale_mat_0 @ x) | world (mm)
    # auto (the reference: meshes culled by the 12-px-dilated masks of all 49 cameras, point clouds scored as they
    # are, as eval.py --mode pcd) | true | false (named as departures)
    cull: Any = "auto"
    mask_dilation: int = 12  # px, disk radius
    density: float = 0.2  # mm: mesh sampling and radius down-sampling
    patch: float = 60  # mm: bounding-box margin (upper margin 2 x patch, as the reference)
    max_dist: float = 20  # mm: distances >= this are dropped from both means


@dataclass
class DtuPrepare:  # run=true: the murre scene of a scan
    images: str = "auto"  # auto (image/ if present) | full (image/, 1600x1200) | crops (MonoSDF 384x384 *_rgb.png)
    source_size: list = field(default_factory=lambda: [1600, 1200])  # the resolution cameras.npz is calibrated for
    link_mode: str = "link"


@dataclass
class DtuBenchmark(BenchmarkOptions):
    """DTU, 15 scans, 3 views; Chamfer distance in mm (murre_paper.tex tab:dtu-all; eval_protocols.md section 3)."""

    name: str = "dtu"
    metric: str = "chamfer"
    unit: str = "mm"
    higher_is_better: bool = False
    scenes: list = field(default_factory=_dtu_scenes)
    paper_columns: list = field(default_factory=lambda: ["Murre", "MonoSDF"])
    default_gt_root: str | None = "{data_root}/Offical_DTU_Dataset"  # ObsMask/, Points/stl/ (MonoSDF's dtu_eval)
    geometry: str = "points"
    protocol: DtuProtocol = field(default_factory=DtuProtocol)
    prepare: DtuPrepare = field(default_factory=DtuPrepare)
    # run=true: the reconstruction's DTU route (configs/fusion/dtu.yaml: consistency-checked point cloud only), with
    # 3 views a pixel can agree with at most 2 others (min_consistent 1 here), and a depth cut-off well beyond the
    # camera distance (10 x the default's, which ends at the far side of the SfM points); SfM points from the
    # dense detector-free matcher triangulated from the known cameras (the paper's DF-SfM triangulation mode)
    recon_overrides: list = field(default_factory=lambda: [
        "fusion=dtu", "fusion.points.min_consistent=1", "fusion.points.depth_max_factor=10", "sfm.matcher=dense"])
    reference: dict = field(default_factory=lambda: {  # the reference evaluation code's (MonoSDF dtu_eval)
        "benchmark.protocol.mask_dilation": 12, "benchmark.protocol.density": 0.2, "benchmark.protocol.patch": 60,
        "benchmark.protocol.max_dist": 20})
    open_choices: dict = field(default_factory=lambda: {
        "benchmark.geometry": "the paper does not say whether DTU was scored on a TSDF mesh or a fused point cloud; "
        "the DTU figure caption says depth maps were fused with Fusibile, so the default scores the fused point cloud "
        "(eval_protocols.md 3.4)",
        "benchmark.protocol.mesh_space": "Murre's units / frame on DTU are unspecified (issue #27 unanswered); "
        "reconstructions of scenes prepared by run=true are in the normalised frame",
        "benchmark.prepare.images": "Murre's DTU input resolution (processing_res) is unspecified; default: the "
        "full-resolution images",
        "benchmark.recon_overrides": "Murre's DTU fusion parameters (Fusibile consistency, TSDF res, depth_max) are "
        "unspecified (issue #27); SfM: the paper triangulates DTU's known cameras with DF-SfM (LoFTR matches), whose "
        "weights cannot be downloaded here, so sfm.matcher=dense (rectified SGBM, left-right checked) stands in "
        "(sfm.matcher=loftr with sfm.loftr.weights=DIR where LoFTR weights exist locally); its automatic grid takes "
        "the fine step (longest side / 160) on DTU's calibrated views, about 4x LoFTR's coarse density: "
        "sfm.dense.grid_step=N fixes it",
        "seed": "the reference's down-sampling shuffle is unseeded; ours is seeded"})


@dataclass
class ReplicaProtocol:
    mesh_space: str = "world"  # world (metres, traj.txt frame) | normalized (MonoSDF frame: scale_mat_0 of cameras.npz)
    # W H fx fy cx cy of the culling frusta (NICE-SLAM)
    camera: list = field(default_factory=lambda: [1200, 680, 600.0, 600.0, 599.5, 339.5])
    traj_file: str = "traj.txt"
    cull: bool = True  # frustum culling with every pose of traj.txt
    obb_enlarge: float = 1.05  # crop to the GT's oriented bounding box enlarged 5 %
    # trimesh (trimesh.bounds.oriented_bounds, the reference) | minimal_approx (Open3D) | pca | aabb
    obb_method: str = "trimesh"
    n_samples: int = 200000
    threshold: float = 0.05
    normals: bool = False  # also normal consistency (not reported by Murre)


@dataclass
class ReplicaPrepare:
    # monosdf (scan<k>/*_rgb.png crops + cameras.npz) | nice_slam (full-res results/frame*.jpg + traj.txt)
    images: str = "monosdf"
    source_size: list = field(default_factory=lambda: [1200, 680])  # cameras.npz calibration resolution (monosdf)
    nice_slam_root: str = "{data_root}/nice_slam"  # <root>/<room0..>/results, traj.txt (prepare.images=nice_slam)
    view_stride: int = 1
    link_mode: str = "link"


@dataclass
class ReplicaBenchmark(BenchmarkOptions):
    """Replica, 3 test scenes; F-score at 5 cm (murre_paper.tex tab:replica-all; eval_protocols.md section 4)."""

    name: str = "replica"
    metric: str = "fscore"
    unit: str = "fraction"
    higher_is_better: bool = True
    # the paper's list; any of data/benchmarks/replica_scenes.csv
    scenes: list = field(default_factory=lambda: ["room_1", "office_0", "office_2"])
    paper_columns: list = field(default_factory=lambda: ["Murre", "MonoSDF", "IGEV-MVS"])
    gt: str = "{gt_root}/cull_GTmesh/{gt_name}.ply"  # {gt_root} = gt_root or data_root
    geometry: str = "mesh"
    protocol: ReplicaProtocol = field(default_factory=ReplicaProtocol)
    prepare: ReplicaPrepare = field(default_factory=ReplicaPrepare)
    reference: dict = field(default_factory=lambda: {  # MonoSDF replica_eval / NICE-SLAM
        "benchmark.protocol.camera": [1200, 680, 600.0, 600.0, 599.5, 339.5], "benchmark.protocol.cull": True,
        "benchmark.protocol.obb_enlarge": 1.05, "benchmark.protocol.obb_method": "trimesh",
        "benchmark.protocol.n_samples": 200000, "benchmark.protocol.threshold": 0.05})
    open_choices: dict = field(default_factory=lambda: {
        "benchmark.prepare.images": "which frames / resolution Murre used per scene is unspecified (its code "
        "hard-codes 1200x680, suggesting full-resolution NICE-SLAM frames)",
        "benchmark.prepare.view_stride": "how many views Murre fused per scene is unspecified",
        "benchmark.scenes": "Murre's test split (room_1, office_0, office_2) differs from MonoSDF's commented code "
        "(office0, office2, office3)",
        "seed": "the reference samples 200k surface points unseeded; ours is seeded"})


@dataclass
class ScannetGt:
    manhattan: str = "{scene_dir}/gt.obj"  # Manhattan-SDF data/scannet/<scene>/gt.obj (world)
    monosdf: str = "{gt_root}/GTmesh_lowres/{scene}.obj"  # MonoSDF's GT (world); {gt_root} = gt_root or data_root


@dataclass
class ScannetProtocol:
    # manhattan (data_root/<scene>: images/, pose/, intrinsic.txt, gt.obj) | monosdf (data_root/scan<k>)
    preset: str = "manhattan"
    mesh_space: str = "normalized"  # normalized (manhattan: world = x / scale + offset; monosdf: scale_mat_0) | world
    refuse: bool = True  # re-render at the test views and TSDF-fuse (both references do)
    voxel: float | None = None  # None: the preset's (manhattan 0.04 m, fused at 0.04*scale normalised; monosdf 0.01 m)
    depth_trunc: float | None = None  # None: the preset's (5.0 in the fusion frame)
    # as pyrender (the reference renderer); needs triangles facing the cameras (murre's TSDF meshes do)
    cull_backfaces: bool = True
    flip_faces: bool = False  # reverse the triangle winding before rendering (meshes wound away from the cameras)
    znear: float = 0.05  # pyrender's clipping planes, in the units of the frame rendered in (manhattan: normalised)
    zfar: float = 100.0
    threshold: float = 0.05
    down_sample: float = 0.02  # voxel down-sampling of the vertices before the distances
    monosdf_frame_stride: int = 10
    monosdf_size: list = field(default_factory=lambda: [1296, 968])


@dataclass
class ScannetPrepare:
    view_stride: int = 1  # manhattan images/ already hold every 10th frame
    link_mode: str = "link"


@dataclass
class ScannetBenchmark(BenchmarkOptions):
    """ScanNet, 4 scenes; F-score at 5 cm (murre_paper.tex tab:scannet-all; eval_protocols.md section 5)."""

    name: str = "scannet"
    metric: str = "fscore"
    unit: str = "fraction"
    higher_is_better: bool = True
    scenes: list = field(default_factory=lambda: ["0050_00", "0084_00", "0580_00", "0616_00"])
    paper_columns: list = field(default_factory=lambda: ["Murre", "MonoSDF", "Depth-Anything v2"])
    gt: ScannetGt = field(default_factory=ScannetGt)
    geometry: str = "mesh"
    protocol: ScannetProtocol = field(default_factory=ScannetProtocol)
    prepare: ScannetPrepare = field(default_factory=ScannetPrepare)
    reference: dict = field(default_factory=lambda: {  # Manhattan-SDF / MonoSDF scannet_eval
        "benchmark.protocol.refuse": True, "benchmark.protocol.voxel": None, "benchmark.protocol.depth_trunc": None,
        "benchmark.protocol.cull_backfaces": True, "benchmark.protocol.flip_faces": False,
        "benchmark.protocol.znear": 0.05, "benchmark.protocol.zfar": 100.0, "benchmark.protocol.threshold": 0.05,
        "benchmark.protocol.down_sample": 0.02, "benchmark.protocol.monosdf_frame_stride": 10,
        "benchmark.protocol.monosdf_size": [1296, 968]})
    open_choices: dict = field(default_factory=lambda: {
        "benchmark.protocol.preset": "Murre's EVAL.md points to Manhattan-SDF while the paper text says "
        "'following MonoSDF'",
        "benchmark.protocol.refuse": "whether Murre's TSDF mesh was re-fused at the test views before scoring is "
        "unspecified",
        "benchmark.prepare.view_stride": "how many views Murre fused per scene is unspecified"})


def _waymo_scenes() -> list:
    return ["003", "019", "036", "069", "081", "126", "139", "140", "146", "148", "157", "181", "200", "204", "226",
            "232", "237", "241", "245", "246", "271", "297", "302", "312", "314", "362", "482", "495", "524", "527",
            "753", "780"]


@dataclass
class WaymoProtocol:
    cameras: list = field(default_factory=lambda: [0, 1, 2])  # 0 FRONT, 1 FRONT_LEFT, 2 FRONT_RIGHT (StreetSurf's)
    lasers: list = field(default_factory=lambda: [0, 1, 2, 3, 4])  # all five LiDARs merged; [0] = TOP only
    clip: float = 80.0  # the prediction is clipped to [0, 80] m
    gt_max_depth: float | None = None  # optional filter of the LiDAR depth (Murre's snippet has none)
    pixel: str = "floor"  # floor (Murre's int()) | round
    frame_range: str = "all"  # all | streetsurf (the frame ranges of StreetSurf's configs)
    missing_frames: str = "error"  # error | skip frames without a prediction


@dataclass
class WaymoPrepare:
    view_stride: int = 1
    camera_model: str = "PINHOLE"  # PINHOLE (distortion ignored, as EmerNeRF) | OPENCV
    link_mode: str = "link"


@dataclass
class WaymoBenchmark(BenchmarkOptions):
    """Waymo, 32 static sequences (NOTR Static-32); depth RMSE vs LiDAR in m (murre_paper.tex tab:waymo-all;
    eval_protocols.md section 6).  data_root = NOTR processed/training (one folder per 3-digit index)."""

    name: str = "waymo"
    metric: str = "rmse"
    unit: str = "m"
    higher_is_better: bool = False
    scenes: list = field(default_factory=_waymo_scenes)
    paper_columns: list = field(default_factory=lambda: ["Murre", "Metric3D", "StreetSurf"])
    geometry: str = "depth"
    protocol: WaymoProtocol = field(default_factory=WaymoProtocol)
    prepare: WaymoPrepare = field(default_factory=WaymoPrepare)
    reference: dict = field(default_factory=lambda: {  # Murre's EVAL.md snippet
        "benchmark.protocol.clip": 80.0, "benchmark.protocol.gt_max_depth": None})
    open_choices: dict = field(default_factory=lambda: {
        "benchmark.protocol.cameras": "the cameras Murre evaluated are unspecified (StreetSurf's paper: 3 frontal, "
        "its later configs: 5)",
        "benchmark.protocol.lasers": "all five LiDARs or TOP only is unspecified",
        "benchmark.protocol.frame_range": "whether Murre applied StreetSurf's per-sequence frame ranges is unspecified",
        "benchmark.protocol.gt_max_depth": "Murre clips only the prediction at 80 m; StreetSurf drops LiDAR beyond "
        "80 m in training",
        "benchmark.protocol.pixel": "LiDAR pixel assignment; Murre's get_sparse_depth truncates with int()",
        "benchmark.prepare.camera_model": "lens distortion: ignored by EmerNeRF's loader"})


BENCHMARK_SCHEMAS = {"dtu": DtuBenchmark, "replica": ReplicaBenchmark, "scannet": ScannetBenchmark,
                     "waymo": WaymoBenchmark}

#: the keys whose values are paths: from the command line they are data, never interpolated
PATH_KEYS = ("data_root", "gt_root", "scene_root", "pred", "pred_root", "out_dir", "collect", "recon.script",
             "recon.settings.model.checkpoint")


def register_configs() -> None:
    """``evaluate_schema`` (the top level) and ``benchmark/<name>`` for each benchmark in Hydra's ConfigStore
    (idempotent)."""
    from hydra.core.config_store import ConfigStore  # lazy: hydra

    cs = ConfigStore.instance()
    cs.store(name="evaluate_schema", node={k: v for k, v in schema_node(EvaluateOptions).items() if k != "benchmark"})
    for name, cls in BENCHMARK_SCHEMAS.items():
        cs.store(group="benchmark", name=name, node=schema_node(cls))


def evaluate_config(cfg, resolve_plain=None) -> dict:
    """The composed evaluate config checked against the schema and completed with its defaults, as a plain
    mapping (``resolve_plain``: the function giving the resolved mapping, default :func:`to_plain`).  Unknown keys,
    wrong types and an unknown benchmark are :class:`ConfigError` naming the key."""
    d = dict((resolve_plain or to_plain)(cfg))
    d.pop("hydra", None)
    bench = d.pop("benchmark", None)
    if not isinstance(bench, dict) or bench.get("name") not in BENCHMARK_SCHEMAS:
        got = bench.get("name") if isinstance(bench, dict) else bench
        raise ConfigError(f"benchmark must be one of {', '.join(BENCHMARK_SCHEMAS)} (benchmark=NAME), got {got!r}")
    opts = build_options(EvaluateOptions, d, "")
    opts.validate()
    opts.benchmark = build_options(BENCHMARK_SCHEMAS[bench["name"]], bench, "benchmark")
    return asdict(opts)
