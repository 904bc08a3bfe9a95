"""Evaluation: depth and geometry metrics (benchmark protocols live in submodules)."""
from murre.evaluation.metrics import (DEPTH_METRICS, GEOMETRY_METRICS, depth_metrics, mesh_metrics, nn_distances,
                                      sample_mesh_points)

__all__ = ["DEPTH_METRICS", "GEOMETRY_METRICS", "depth_metrics", "mesh_metrics", "nn_distances",
           "sample_mesh_points"]
