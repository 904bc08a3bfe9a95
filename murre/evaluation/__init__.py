"""Evaluation, the bottom layer: depth and geometry metrics (:mod:`murre.evaluation.metrics`), geometry and
camera files (:mod:`murre.evaluation.common`) and the scoring of one reconstruction against the ground
truth in its scene folder (:mod:`murre.evaluation.scene`).  The benchmark protocols and the harness behind
``scripts/evaluate.py`` build on these in :mod:`murre.benchmarks` (see docs/evaluation.md)."""
from murre.evaluation.common import EvaluationError, Geometry, load_geometry, save_geometry
from murre.evaluation.metrics import DEPTH_METRICS, GEOMETRY_METRICS, depth_metrics, mesh_metrics, nn_distances, sample_mesh_points

__all__ = [
    "DEPTH_METRICS", "GEOMETRY_METRICS", "depth_metrics", "mesh_metrics", "nn_distances", "sample_mesh_points",
    "EvaluationError", "Geometry", "load_geometry", "save_geometry",
]
