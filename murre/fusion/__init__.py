"""Fusion of per-view depth maps: TSDF (Open3D VoxelBlockGrid, streaming, chunked, floater removal) and
point-cloud fusion with a cross-view geometric consistency check; binary PLY output; the fusion of a work
folder (:func:`fuse_work_dir`, the fusion stage of a run and ``scripts/fuse.py``)."""
from murre.fusion.ply import PointStreamWriter, read_mesh_ply, read_points_ply, write_mesh_ply, write_points_ply
from murre.fusion.points import FusedPoints, PointFusionOptions, fuse_points
from murre.fusion.tsdf import FusedMesh, TsdfGeometry, TsdfOptions, fuse_tsdf, resolve_geometry
from murre.fusion.views import Bounds, FusionView, fusion_views, read_depth_file, scene_bounds, sfm_points
from murre.fusion.work import FusionOptions, fuse_work_dir, point_neighbors

__all__ = ["TsdfOptions", "TsdfGeometry", "FusedMesh", "fuse_tsdf", "resolve_geometry", "PointFusionOptions",
           "FusedPoints", "fuse_points", "FusionView", "fusion_views", "Bounds", "scene_bounds", "sfm_points",
           "read_depth_file", "write_mesh_ply", "write_points_ply", "PointStreamWriter", "read_mesh_ply",
           "read_points_ply", "FusionOptions", "fuse_work_dir", "point_neighbors"]
