"""``export(work_dir, fmt, out_dir, options)``: check the options, the output folder and the inputs, then
write one format."""
from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Callable

import numpy as np

from murre.core.atomic import OutputError, is_writable_dir, os_error_message
from murre.core.lock import work_lock
from murre.export.colmap import write_colmap
from murre.export.depth import write_depth
from murre.export.frames import resolve_frame
from murre.export.inputs import export_views, file_stems, load_export_points
from murre.export.nerfstudio import write_nerfstudio
from murre.export.options import FORMATS, ExportError, ExportOptions
from murre.export.writing import check_out_dir
from murre.sfm import load_sfm

__all__ = ["export", "export_nerfstudio", "export_colmap", "export_depth", "prepare", "input_folders"]


def input_folders(work: Path) -> tuple[list[Path], list[Path]]:
    """(the scene folder, the image folders): what an export reads and must never replace.  The scene folder
    comes from ``run.json``, or is the SfM image folder's parent when that lies outside the work folder."""
    scenes, images = [], []
    try:
        image_dir = Path(load_sfm(work).image_dir)
    except ValueError:
        image_dir = None
    if image_dir is not None:
        images.append(image_dir)
        if not Path(os.path.abspath(image_dir)).is_relative_to(Path(os.path.abspath(work))):
            scenes.append(image_dir.parent)
    try:
        scene = (json.loads((work / "run.json").read_text()).get("summary") or {}).get("scene")
    except (OSError, ValueError, AttributeError):
        scene = None
    if scene:
        scenes.append(Path(scene))
    return scenes, images


def prepare(work: Path, o: ExportOptions, log: Callable[[str], None] = print):
    """What the nerfstudio and COLMAP exports both start from: the frame's transform, the views and their file
    stems, and the points (colours, source, normals) in that frame."""
    transform, _ = resolve_frame(work, o)
    views = export_views(work, transform, log=log)
    stems = file_stems([v.name for v in views])
    P, C, src, N = load_export_points(work, o, log=log)
    if transform is not None:
        P = transform.points(P)
        N = None if N is None else N @ np.asarray(transform.R).T
    return transform, views, stems, (P, C, src, N)


def export(work_dir: Path | str, fmt: str, out_dir: Path | str | None = None, options: ExportOptions | None = None,
           log: Callable[[str], None] = print) -> Path:
    """Export ``work_dir`` as ``fmt`` (nerfstudio | colmap | depth) into ``out_dir`` (default WORK/export/<fmt>).

    Refused in one line (:class:`ExportError` / :class:`~murre.core.errors.OutputError`): bad options, an
    ``out_dir`` that is not new, empty or an earlier export of murre's (see :mod:`murre.export.writing`), inputs
    that are not what the stages wrote, an output that cannot be written (nothing is left behind)."""
    work = Path(work_dir)
    if not work.is_dir():
        raise ExportError(f"{work}: work folder does not exist")
    if fmt not in FORMATS:
        raise ExportError(f"unknown export format {fmt!r} (formats: {', '.join(FORMATS)})")
    o = options or ExportOptions()
    o.validate()
    out = Path(out_dir) if out_dir is not None else work / "export" / fmt
    check_out_dir(out, work, *input_folders(work))
    # the work folder's lock, so no run writes the inputs while they are read (a read-only work folder, e.g.
    # an archived one, cannot be written by anyone: it is read without the lock)
    with work_lock(work) if is_writable_dir(work) else contextlib.nullcontext():
        return _export(work, fmt, out, o, log)


def _export(work: Path, fmt: str, out: Path, o: ExportOptions, log: Callable[[str], None]) -> Path:
    try:
        if fmt == "depth":
            return write_depth(work, out, o, log=log)
        scene = prepare(work, o, log=log)
        if fmt == "nerfstudio":
            scene = (scene[0], scene[1], scene[2], scene[3][:3])
            return write_nerfstudio(work, out, o, scene, log=log)
        return write_colmap(work, out, o, scene, log=log)
    except OSError as e:  # reading an input (the export's own writes are translated where they happen)
        raise OutputError(os_error_message(e, e.filename or out)) from None


def export_nerfstudio(work_dir: Path | str, out_dir: Path | str | None = None, options: ExportOptions | None = None,
                      log: Callable[[str], None] = print) -> Path:
    """``export(work_dir, "nerfstudio", ...)``: transforms.json, images/, depth/, points3D.ply."""
    return export(work_dir, "nerfstudio", out_dir, options, log)


def export_colmap(work_dir: Path | str, out_dir: Path | str | None = None, options: ExportOptions | None = None,
                  log: Callable[[str], None] = print) -> Path:
    """``export(work_dir, "colmap", ...)``: sparse/0, images/, zdepth/ and 3DGS's depths/ + depth_params.json."""
    return export(work_dir, "colmap", out_dir, options, log)


def export_depth(work_dir: Path | str, out_dir: Path | str | None = None, options: ExportOptions | None = None,
                 log: Callable[[str], None] = print) -> Path:
    """``export(work_dir, "depth", ...)``: sfm/ (and metres/) depth maps with cameras.json."""
    return export(work_dir, "depth", out_dir, options, log)
