"""Exports of a reconstruction (a work folder) into the formats of the tools used next: nerfstudio
(NeRF / splatfacto), COLMAP (gsplat, the original 3DGS with its depth regularisation, OpenMVS via its COLMAP
importer) and plain depth maps with their cameras.

``export(work_dir, fmt, out_dir, options)``; ``scripts/export.py WORK format=nerfstudio|colmap|depth [key=value]``
(docs/exports.md).  One module per format (:mod:`.nerfstudio`, :mod:`.colmap`, :mod:`.depth`); the inputs and
their checks in :mod:`.inputs`, the output folder's rules (atomic, umask, replaces only its own earlier export)
in :mod:`.writing`, frames in :mod:`.frames`, the options in :mod:`.options`.

What is read from the work folder (see ``murre.reconstruct``): the SfM model (``sfm/model``, pinhole, with
its undistorted images), the depth maps ``depth/<name>.npy`` (z-depth along the camera's optical axis, SfM
units; each checked against its sidecar's record), the fused ``mesh.ply`` / ``points.ply`` (checked against
``run.json``'s record and their PLY header) and, for metric output, the similarity into the ground-truth
frame that the evaluation stage wrote to ``metrics.json`` (``alignment``).

Frames.  ``frame="sfm"`` (default) keeps the SfM world frame and units: poses, points and depth stay
consistent with each other and with ``mesh.ply``.  ``frame="metric"`` applies the metric transform
``x_m = s R x + t`` (the GT similarity times ``gt_unit_m`` metres per GT unit, or a given ``metric_scale``)
to poses, points and depth alike.
"""
from __future__ import annotations

from murre.export.colmap import fit_depth_params, view_tracks
from murre.export.frames import MetricTransform, metric_transform, opencv_to_opengl_c2w
from murre.export.inputs import ExportView, export_views, load_export_points, sample_surface
from murre.export.nerfstudio import NS_DEPTH_UNIT
from murre.export.options import FORMATS, IMAGE_MODES, ExportError, ExportOptions
from murre.export.run import export, export_colmap, export_depth, export_nerfstudio
from murre.export.writing import MANIFEST, png16_global_scale

__all__ = ["ExportOptions", "ExportError", "MetricTransform", "ExportView", "export", "export_nerfstudio",
           "export_colmap", "export_depth", "metric_transform", "export_views", "sample_surface",
           "load_export_points", "opencv_to_opengl_c2w", "png16_global_scale", "fit_depth_params", "view_tracks",
           "FORMATS", "IMAGE_MODES", "MANIFEST", "NS_DEPTH_UNIT"]
