"""nerfstudio: ``OUT/transforms.json`` + ``OUT/images/`` + ``OUT/depth/<stem>.png`` + ``OUT/points3D.ply``.

Depth is written for nerfstudio's *default* ``depth_unit_scale_factor`` (1e-3, i.e. millimetres): nerfstudio
reads that factor only from its own config (``NerfstudioDataParserConfig.depth_unit_scale_factor`` in
``nerfstudio/data/dataparsers/nerfstudio_dataparser.py``), never from ``transforms.json``, and multiplies
every depth value it reads by it and by its pose scale (``DepthDataset.get_metadata`` in
``nerfstudio/data/datasets/depth_dataset.py``).  So a depth map holds 1000 x the z-depth in the frame's units:
a 16-bit PNG (0 = no depth) when the deepest pixel fits (<= 65.535 units) and the nearest 1 % of pixels are
at least 0.5 units away (the 0.5-unit rounding then stays under 0.1 %), else a float32 ``.npy`` of the same
values (nerfstudio's reader takes both, ``get_depth_image_from_path`` in ``nerfstudio/data/utils/data_utils.py``).
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable

import numpy as np

from murre.export.frames import opencv_to_opengl_c2w
from murre.export.inputs import ExportView
from murre.export.options import ExportOptions
from murre.export.writing import PNG16_MAX, Staging, place_image, provenance, write_png16
from murre.fusion.ply import write_points_ply

__all__ = ["write_nerfstudio", "NS_DEPTH_UNIT", "nerfstudio_depth_format"]

NS_DEPTH_UNIT = 1e-3  # nerfstudio's default depth_unit_scale_factor: a stored value x 1e-3 = depth


def nerfstudio_depth_format(views: list[ExportView]) -> tuple[str, float, float]:
    """("png" or "npy", the deepest pixel, the smallest per-view 1st percentile of depth), read one view at a time."""
    dmax, dlow = 0.0, np.inf
    for v in views:
        d = v.load_depth()
        ok = d > 0
        if ok.any():
            dmax = max(dmax, float(d[ok].max()))
            dlow = min(dlow, float(np.percentile(d[ok], 1)))
    fits = dmax / NS_DEPTH_UNIT <= PNG16_MAX and (not np.isfinite(dlow) or dlow >= 500 * NS_DEPTH_UNIT)
    return ("png" if fits else "npy"), dmax, dlow


def write_nerfstudio(work: Path, out: Path, o: ExportOptions, scene, log: Callable[[str], None] = print) -> Path:
    """Write the export (checked options and folder); ``scene``: what :func:`murre.export.run.prepare` read (transform, views, stems, points)."""
    transform, views, stems, (P, C, src) = scene
    fmt, dmax, _ = nerfstudio_depth_format(views)
    stage = Staging(out, "nerfstudio")
    with stage.building() as tmp:
        intr = [(float(v.K[0, 0]), float(v.K[1, 1]), float(v.K[0, 2]), float(v.K[1, 2]), v.width, v.height)
                for v in views]
        shared = len(set(intr)) == 1
        keys = ("fl_x", "fl_y", "cx", "cy", "w", "h")
        frames, placed = [], set()
        for v, k in zip(views, intr):
            img_rel = f"images/{v.name}"
            if o.images != "none":
                placed.add(place_image(v.image_path, tmp / img_rel, o.images, out / img_rel))
            else:
                img_rel = os.path.relpath(v.image_path.resolve(), Path(os.path.abspath(out)))
            depth_rel = f"depth/{stems[v.name]}.{fmt}"
            values = v.load_depth() / np.float32(NS_DEPTH_UNIT)
            (tmp / depth_rel).parent.mkdir(parents=True, exist_ok=True)
            if fmt == "png":
                write_png16(tmp / depth_rel, values, 1.0)
            else:
                np.save(tmp / depth_rel, values.astype(np.float32))
            fr = {"file_path": img_rel, "transform_matrix": opencv_to_opengl_c2w(v.cam_from_world).tolist(),
                  "depth_file_path": depth_rel}
            if not shared:
                fr.update({kk: (int(val) if kk in ("w", "h") else val) for kk, val in zip(keys, k)})
            frames.append(fr)
        write_points_ply(tmp / "points3D.ply", P, colors=C)
        meta: dict = {"camera_model": "OPENCV"}
        if shared:
            meta.update({kk: (int(val) if kk in ("w", "h") else val) for kk, val in zip(keys, intr[0])})
        units = "metres" if transform is not None else "SfM units"
        depth_note = (f"z-depth x 1000 ({'uint16 PNG' if fmt == 'png' else 'float32 .npy'}; 0 = no depth): nerfstudio's "
                      f"default depth_unit_scale_factor 1e-3 gives depth in {units}")
        prov = provenance(work, o, transform, points_source=src, num_points=int(len(P)), depth=depth_note,
                          depth_format=fmt, max_depth=dmax, images=o.images, images_placed=sorted(placed))
        meta.update({"frames": frames, "ply_file_path": "points3D.ply", "depth_unit_scale_factor": NS_DEPTH_UNIT,
                     "applied_transform": np.eye(4)[:3].tolist(), "murre": prov})
        (tmp / "transforms.json").write_text(json.dumps(meta, indent=1))
        stage.commit(prov)
    log(f"[export] nerfstudio: {len(views)} frames, depth {fmt} in 1/1000 {units} (nerfstudio's default scale), "
        f"{len(P)} points ({src}), images {o.images} -> {out / 'transforms.json'}")
    return out
