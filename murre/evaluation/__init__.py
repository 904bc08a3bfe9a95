"""Evaluation: depth and geometry metrics, the benchmark protocols (DTU, Replica, ScanNet, Waymo), the
harness behind ``scripts/evaluate.py``, tables and plots (see docs/evaluation.md)."""
from murre.evaluation.common import EvaluationError, Geometry, load_geometry, save_geometry
from murre.evaluation.dtu import cull_dtu, densify_mesh, dtu_chamfer, evaluate_dtu_scene, radius_downsample
from murre.evaluation.metrics import (DEPTH_METRICS, GEOMETRY_METRICS, depth_metrics, mesh_metrics, nn_distances,
                                      sample_mesh_points)
from murre.evaluation.replica import cull_frustum, evaluate_replica_scene, obb_crop, replica_metrics
from murre.evaluation.scannet import evaluate_scannet_scene, refuse, render_depth, scannet_prf, voxel_downsample
from murre.evaluation.waymo import evaluate_waymo_scene, project_lidar, rmse_frame

__all__ = [
    "DEPTH_METRICS", "GEOMETRY_METRICS", "depth_metrics", "mesh_metrics", "nn_distances", "sample_mesh_points",
    "EvaluationError", "Geometry", "load_geometry", "save_geometry",
    "cull_dtu", "densify_mesh", "radius_downsample", "dtu_chamfer", "evaluate_dtu_scene",
    "cull_frustum", "obb_crop", "replica_metrics", "evaluate_replica_scene",
    "render_depth", "refuse", "voxel_downsample", "scannet_prf", "evaluate_scannet_scene",
    "project_lidar", "rmse_frame", "evaluate_waymo_scene",
    "evaluate",
]


def evaluate(cfg, out_dir=None, verbose=True):
    """Run/score a benchmark from its config (see :func:`murre.evaluation.harness.evaluate`)."""
    from murre.evaluation.harness import evaluate as _evaluate

    return _evaluate(cfg, out_dir=out_dir, verbose=verbose)
