"""Fusion of a work folder (the fusion stage of a run, and ``scripts/fuse.py``): its options
(:class:`FusionOptions`, the ``fusion`` config group), the views with a finished depth map, the TSDF mesh
``WORK/mesh.ply`` and / or the point cloud ``WORK/points.ply``, and the point fusion's neighbours."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from murre.core.errors import ConfigError
from murre.core.lock import work_lock
from murre.depth.options import DEFAULT_MAX_RESOLUTION
from murre.depth.sparse import load_view_points, sparse_path
from murre.fusion.points import PointFusionOptions, fuse_points, neighbors_by_distance, neighbors_from_point_ids
from murre.fusion.tsdf import TsdfOptions, fuse_tsdf, resolve_geometry
from murre.fusion.views import FusionView, fusion_views, scene_bounds, sfm_points

__all__ = ["FusionOptions", "FUSION_METHODS", "fuse_work_dir", "point_neighbors", "work_dir_views", "point_voxel"]

FUSION_METHODS = ("both", "tsdf", "points")


@dataclass
class FusionOptions:
    method: str = "both"  # both | tsdf (mesh.ply) | points (points.ply)
    neighbors: str = "shared_points"  # point fusion neighbours: shared_points (SfM covisibility) | distance
    max_resolution: int = DEFAULT_MAX_RESOLUTION  # depth maps with a longer side above this are read downscaled; 0: no cap
    tsdf: TsdfOptions = field(default_factory=TsdfOptions)
    points: PointFusionOptions = field(default_factory=PointFusionOptions)

    def validate(self) -> None:
        if self.method not in FUSION_METHODS:
            raise ConfigError(f"fusion.method must be one of {FUSION_METHODS}, got {self.method!r}")
        if self.neighbors not in ("shared_points", "distance"):
            raise ConfigError(f"fusion.neighbors must be shared_points or distance, got {self.neighbors!r}")
        if self.max_resolution < 0 or 0 < self.max_resolution < 16:
            raise ConfigError(f"fusion.max_resolution must be 0 (no cap) or >= 16 px, got {self.max_resolution}")
        self.tsdf.validate()
        self.points.validate()


def fuse_work_dir(work_dir: Path | str, options: FusionOptions | None = None, log: Callable[[str], None] = print,
                  progress: bool = True) -> dict:
    """Fuse the depth maps of a work folder into ``mesh.ply`` / ``points.ply`` there; returns the stats.

    The views are the SfM model's registered views with a finished depth map, in the SfM frame.  Depth
    maps larger than ``options.max_resolution`` are read downscaled; the points are fused at the TSDF
    voxel (``points.voxel_size`` if set: one point per voxel, checked at that resolution) unless
    ``points.keep_all`` (every pixel checked, every consistent pixel a point).  Holds the work folder's lock
    (:mod:`murre.core.lock`)."""
    work = Path(work_dir)
    fo = options or FusionOptions()
    try:
        fo.validate()
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError(str(e)) from None
    with work_lock(work):
        return _fuse(work, fo, log, progress)


def work_dir_views(work: Path | str, options: FusionOptions, log: Callable[[str], None] = print):
    """(views, bounds) of a work folder as its fusion reads them: the registered views with a finished depth map
    (read capped at ``options.max_resolution``) and the bounds of the SfM points."""
    return fusion_views(work, log=log, max_resolution=options.max_resolution), scene_bounds(sfm_points(work))


def point_voxel(fviews: list[FusionView], bounds, options: FusionOptions) -> float:
    """The point fusion's voxel: ``points.voxel_size``, else the TSDF's (derived from the scene)."""
    return options.points.voxel_size or resolve_geometry(fviews, bounds, options.tsdf).voxel_size


def _fuse(work: Path, fo: FusionOptions, log: Callable[[str], None], progress: bool) -> dict:
    fviews, bounds = work_dir_views(work, fo, log)
    big = [v for v in fviews if v.capped_size() is not None]
    if big:
        v = big[0]
        log(f"[fusion] {len(big)} depth map(s) larger than fusion.max_resolution={fo.max_resolution} px are read "
            f"downscaled, e.g. {v.name!r} {v.depth_size[0]}x{v.depth_size[1]} -> "
            f"{'x'.join(map(str, v.capped_size()))} (fusion.max_resolution=0 keeps the full size)")
    stats = {}
    if fo.method in ("both", "tsdf"):
        mesh = fuse_tsdf(fviews, bounds, fo.tsdf, log=log, progress=progress)
        mesh.write(work / "mesh.ply")
        stats["tsdf"] = mesh.stats
    if fo.method in ("both", "points"):
        nb = point_neighbors(work, fviews, fo)
        voxel = None if fo.points.keep_all else point_voxel(fviews, bounds, fo)
        res = fuse_points(fviews, work / "points.ply", fo.points, neighbors=nb, bounds=bounds,
                          log=log, progress=progress, voxel_size=voxel)
        stats["points"] = res.stats
    return stats


def point_neighbors(work_dir: Path | str, fviews: list[FusionView], options: FusionOptions) -> dict[str, list[str]]:
    """Point fusion's neighbours of each view: ``options.neighbors`` (shared SfM points, where a view has
    none the nearest cameras) among ``fviews`` of the work folder."""
    k = options.points.num_neighbors
    nb = neighbors_by_distance(fviews, k)
    if options.neighbors == "shared_points":
        ids = {}
        for v in fviews:
            p = sparse_path(work_dir, v.name)
            vp = load_view_points(p) if p.is_file() else None
            ids[v.name] = vp.point3D_id if vp is not None and vp.point3D_id is not None else np.zeros(0, np.int64)
        shared = neighbors_from_point_ids(ids, k)
        nb = {n: (shared.get(n) or nb[n]) for n in nb}
    return nb
