"""Plain depth maps: ``OUT/sfm/<stem>.npy|.png`` (+ ``depth_scale.json``, ``cameras.json``) and, when a metric
transform is known, ``OUT/metres/`` likewise.  ``cameras.json`` holds each view's intrinsics ``K``, pose
``cam_from_world`` (in that folder's frame) and size: the maps are at the undistorted image size, the SfM
model's PINHOLE cameras, so they back-project without the COLMAP model."""
from __future__ import annotations

from pathlib import Path
from typing import Callable

from murre.export.frames import resolve_frame
from murre.export.inputs import export_views, file_stems
from murre.export.options import ExportOptions
from murre.export.writing import Staging, provenance, write_depth_folder

__all__ = ["write_depth"]


def write_depth(work: Path, out: Path, o: ExportOptions, log: Callable[[str], None] = print) -> Path:
    _, mt = resolve_frame(work, o)
    views = export_views(work, None, log=log)
    stems = file_stems([v.name for v in views])
    metric_views = export_views(work, mt, log=lambda s: None) if mt is not None else None
    stage = Staging(out, "depth")
    with stage.building() as tmp:
        recs = {"sfm": write_depth_folder(views, tmp / "sfm", "sfm", False, stems)}
        if metric_views is not None:
            recs["metres"] = write_depth_folder(metric_views, tmp / "metres", "metres", True, stems)
        sizes = sorted({(v.width, v.height) for v in views})
        stage.commit(provenance(work, o, None, metric_transform=mt.to_dict() if mt is not None else None,
                                folders=recs, names={stems[v.name]: v.name for v in views},
                                image_size=[f"{w}x{h}" for w, h in sizes],
                                image_size_note="undistorted (the SfM model's PINHOLE cameras); see cameras.json"))
    size = ", ".join(f"{w}x{h}" for w, h in sizes)
    log(f"[export] depth: {len(views)} views at {size} (undistorted) with cameras.json -> {out / 'sfm'}"
        + (f" and {out / 'metres'}" if mt is not None else " (no metric transform: SfM units only)"))
    return out
