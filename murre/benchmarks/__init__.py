"""Benchmark drivers, the top layer: one module per benchmark (:mod:`~murre.benchmarks.dtu`,
:mod:`~murre.benchmarks.replica`, :mod:`~murre.benchmarks.scannet`, :mod:`~murre.benchmarks.waymo`) holding
its protocol (the scoring), its scene specs and its known views, and the generic harness behind
``scripts/evaluate.py`` (:mod:`murre.benchmarks.harness`) with the paper's numbers, tables, plots and the
Hydra sweep callbacks, and the configuration's schema (:mod:`murre.benchmarks.config`: one dataclass per
benchmark, registered in Hydra's ConfigStore when this package is imported).  They build on
:mod:`murre.evaluation` (metrics) and :mod:`murre.reconstruct`."""
from murre.benchmarks.config import register_configs
from murre.benchmarks.dtu import cull_dtu, densify_mesh, dtu_chamfer, evaluate_dtu_scene, radius_downsample
from murre.benchmarks.harness import evaluate
from murre.benchmarks.replica import cull_frustum, evaluate_replica_scene, obb_crop, replica_metrics
from murre.benchmarks.scannet import evaluate_scannet_scene, refuse, render_depth, scannet_prf, voxel_downsample
from murre.benchmarks.waymo import evaluate_waymo_scene, project_lidar, rmse_frame

__all__ = [
    "cull_dtu", "densify_mesh", "radius_downsample", "dtu_chamfer", "evaluate_dtu_scene",
    "cull_frustum", "obb_crop", "replica_metrics", "evaluate_replica_scene",
    "render_depth", "refuse", "voxel_downsample", "scannet_prf", "evaluate_scannet_scene",
    "project_lidar", "rmse_frame", "evaluate_waymo_scene",
    "evaluate", "register_configs",
]

register_configs()  # the schema nodes of configs/evaluate.yaml (murre.benchmarks.config), before any composition
