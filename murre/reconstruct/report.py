"""``report.html``: one self-contained page per reconstruction, rendered from ``templates/report.html.j2``
(jinja2, autoescaped).

At the top an interactive 3D view (plotly.js from the ``plotly`` package, embedded in the page, so it works
offline): the fused mesh decimated to ``max_triangles`` (or the point cloud), the SfM cameras as frusta and
the sparse points (:mod:`murre.reconstruct.report_3d`); then a static top view of the camera layout (a PNG,
which is what prints), links to the outputs and to the exports in ``WORK/export/`` (with the commands that
make them), the metrics, the SfM summary and the timings.  Per view: the image, its SfM points over it, the
coloured depth, the uncertainty (when the depth source wrote one) and the relative error against the GT
depth (when the scene has it), each map with a colour bar and its value range (depth and SfM points share
the view's depth range).  Images are JPEG thumbnails in ``report_files/`` beside the page
(``embed_images=True`` puts them into the HTML as data URIs instead).  Scripts at the end mark
``<body data-images-broken="N" data-scene3d="ok" data-scene3d-rect="x,y,w,h" data-console-errors="[...]">``
once the page has loaded, which the tests read back from Chromium.
"""
from __future__ import annotations

import base64
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from murre.core.atomic import OutputError, apply_default_mode, atomic_open, os_error_message, read_json
from murre.core.vis import color_range, colorize, colormap_css, draw_points
from murre.depth.predict import depth_files, is_finished
from murre.depth.sparse import load_view_points, sparse_path
from murre.evaluation.scene import depth_pair, load_gt_depth
from murre.export.writing import MANIFEST
from murre.fusion.views import read_depth_file
from murre.reconstruct.report_3d import build_scene3d, plotly_js
from murre.scene.images import read_rgb, to_uint8
from murre.sfm import format_summary, load_sfm

__all__ = ["ReportOptions", "write_report", "MAX_TRIANGLES"]

MAX_TRIANGLES = 200_000


@dataclass
class ReportOptions:
    enabled: bool = True
    max_views: int | None = None  # views shown (evenly spread); None: all
    thumb_width: int = 320
    embed_images: bool = False
    jpeg_quality: int = 85
    viewer: bool = True  # the interactive 3D view (plotly.js, ~4.6 MB, embedded in the page)
    max_triangles: int = 100_000  # the mesh in the 3D view is decimated to at most this (<= 200000)
    max_points: int = 50_000  # point cloud / SfM points drawn in the 3D view (subsampled)

    def validate(self) -> None:
        if not 1 <= self.max_triangles <= MAX_TRIANGLES:
            raise ValueError(f"report.max_triangles must be in [1, {MAX_TRIANGLES}] (what a browser draws smoothly), "
                             f"got {self.max_triangles!r}")
        if not 1 <= self.max_points <= MAX_TRIANGLES:
            raise ValueError(f"report.max_points must be in [1, {MAX_TRIANGLES}], got {self.max_points!r}")
        if self.max_views is not None and self.max_views < 1:
            raise ValueError(f"report.max_views must be >= 1 or null, got {self.max_views!r}")
        if self.thumb_width < 16:
            raise ValueError(f"report.thumb_width must be >= 16, got {self.thumb_width!r}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"report.jpeg_quality must be in [1, 100], got {self.jpeg_quality!r}")


_TEMPLATES = Path(__file__).with_name("templates")
EXPORT_COMMANDS = ("python scripts/export.py {work} format=nerfstudio   # nerfstudio (splatfacto, depth-nerfacto)",
                   "python scripts/export.py {work} format=colmap       # gsplat, 3DGS (-d depths), COLMAP readers",
                   "python scripts/export.py {work} format=depth        # depth maps + cameras.json")


def _fmt(v, digits=4) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        if not np.isfinite(v):
            return "-"
        return f"{v:.{digits}g}"
    return str(v)


def _environment():
    import jinja2

    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(_TEMPLATES)), autoescape=True,
                             undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True)
    env.filters["num"] = _fmt
    return env


def _thumb(rgb: np.ndarray, width: int) -> np.ndarray:
    import cv2

    h, w = rgb.shape[:2]
    if w <= width:
        return rgb
    return cv2.resize(rgb, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)


class _Assets:
    def __init__(self, folder: Path, embed: bool, quality: int, width: int, link_name: str):
        self.folder, self.embed, self.quality, self.width, self.link_name = folder, embed, quality, width, link_name
        if not embed:
            folder.mkdir(parents=True, exist_ok=True)

    def add(self, key: str, rgb: np.ndarray) -> str:
        import cv2

        img = cv2.cvtColor(np.ascontiguousarray(_thumb(rgb, self.width)), cv2.COLOR_RGB2BGR)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:
            raise OSError(f"cannot encode report image {key}")
        if self.embed:
            return "data:image/jpeg;base64," + base64.b64encode(buf.tobytes()).decode("ascii")
        (self.folder / f"{key}.jpg").write_bytes(buf.tobytes())
        return f"{self.link_name}/{key}.jpg"

    def add_png(self, key: str, data: bytes) -> str:
        """An already encoded PNG (a figure)."""
        if self.embed:
            return "data:image/png;base64," + base64.b64encode(data).decode("ascii")
        (self.folder / f"{key}.png").write_bytes(data)
        return f"{self.link_name}/{key}.png"


def _pick(n: int, k: int | None) -> list[int]:
    if k is None or k >= n:
        return list(range(n))
    return sorted(set(np.linspace(0, n - 1, k).round().astype(int).tolist()))


def _bar(cmap: str, lo: float, hi: float, unit: str, percent: bool = False) -> dict:
    """A colour bar: the colormap as a CSS gradient and its range (what the map's ends mean)."""
    f = (lambda x: f"{100 * x:.0f} %") if percent else (lambda x: _fmt(x, 3))
    return {"css": colormap_css(cmap), "lo": f(lo), "hi": f(hi), "unit": unit}


def _rel(path: Path, base: Path) -> str:
    return Path(os.path.relpath(path, base)).as_posix()


def _outputs(work: Path, base: Path) -> list[dict]:
    items = [("mesh.ply", "fused mesh (PLY)"), ("points.ply", "fused point cloud (PLY)"),
             ("metrics.json", "metrics against the ground truth"), ("run.json", "the run's stages and settings"),
             ("reconstruct.log", "the run's log"), ("sfm/model", "SfM model (COLMAP binary)"),
             ("depth", "depth maps (depth/<image>.npy: z-depth, SfM units)")]
    out = []
    for rel, label in items:
        p = work / rel
        if p.exists():
            note = f"{p.stat().st_size / 2 ** 20:.1f} MB" if p.is_file() else ""
            out.append({"href": _rel(p, base), "label": f"{rel} - {label}", "note": note})
    return out


def _exports(work: Path, base: Path) -> list[dict]:
    """Links to the export folders of ``WORK/export/`` that carry murre's manifest."""
    root = work / "export"
    out = []
    if not root.is_dir():
        return out
    for d in sorted(root.iterdir()):
        man = read_json(d / MANIFEST)
        if not d.is_dir() or not isinstance(man, dict):
            continue
        fmt = str(man.get("format", "?"))
        main = {"nerfstudio": "transforms.json", "colmap": "sparse/0", "depth": "sfm"}.get(fmt)
        target = d / main if main and (d / main).exists() else d
        out.append({"href": _rel(target, base), "label": f"export/{d.name} ({fmt})",
                    "note": f"frame {man.get('frame', '?')}, images {man.get('images', '-')}"})
    return out


def write_report(out_path: Path | str, *, work_dir: Path | str, scene_dir: Path | str, title: str,
                 source_note: str, is_baseline: bool, sfm_summary: dict, stages: dict, metrics: dict | None,
                 fusion_stats: dict | None, views, gt=None, gt_scale: float | None = None, gt_depth_scale: float = 0.001,
                 options: ReportOptions | None = None, log: Callable[[str], None] = print,
                 progress: bool = True) -> Path:
    """Write ``out_path`` (and ``report_files/`` beside it).  ``views``: :class:`murre.scene.View` s."""
    from tqdm.auto import tqdm

    opt = options or ReportOptions()
    opt.validate()
    out_path = Path(out_path)
    work_dir = Path(work_dir)
    sfm = load_sfm(work_dir)
    image_dir = sfm.image_dir
    folder = out_path.parent / "report_files"
    base = out_path.parent
    try:
        tmp_folder = Path(tempfile.mkdtemp(prefix=".tmp_report_files.", dir=out_path.parent))
    except OSError as e:
        raise OutputError(os_error_message(e, folder, "cannot write")) from None
    try:
        apply_default_mode(tmp_folder, directory=True)
        assets = _Assets(tmp_folder, opt.embed_images, opt.jpeg_quality, opt.thumb_width, folder.name)
        ctx: dict = {"title": title, "scene_dir": str(scene_dir), "work_dir": str(work_dir), "source_note": source_note,
                     "is_baseline": is_baseline, "plotly_js": None, "scene3d": None, "scene3d_note": "",
                     "layout_png": None}

        # 3D view and camera layout
        rec = sfm.reconstruction
        pts = list(rec.points3D.values())
        P = np.array([p.xyz for p in pts], np.float64).reshape(-1, 3)
        Cs = np.array([p.color for p in pts], np.uint8).reshape(-1, 3)
        if views:
            s3 = build_scene3d(work_dir, views, P, Cs, opt.max_triangles, opt.max_points)
            ctx["layout_png"] = assets.add_png("camera_layout", s3.layout_png)
            if opt.viewer:
                ctx["plotly_js"] = plotly_js()
                ctx["scene3d"] = s3.figure_json
                what = (f"Fused mesh: {s3.shown} of {s3.total} triangles" if s3.source == "mesh" else
                        f"Fused point cloud: {s3.shown} of {s3.total} points" if s3.source == "points" else
                        "No fused geometry: SfM points only")
                ctx["scene3d_note"] = (f"{what}; {s3.cameras} SfM cameras (red frusta); {s3.sparse_points} SfM points "
                                       f"(in the legend). Offline: the viewer (plotly.js) is embedded in this page.")

        ctx["outputs"] = _outputs(work_dir, base)
        ctx["exports"] = _exports(work_dir, base)
        ctx["export_commands"] = [c.format(work=work_dir) for c in EXPORT_COMMANDS]

        # metrics
        m_ctx = None
        if metrics:
            tables = []
            if "depth" in metrics:
                d = metrics["depth"]["mean"]
                keys = ["abs_rel", "rmse", "delta1", "delta2", "delta3", "coverage"]
                tables.append({"title": "Depth (mean over views" + (", median-scaled" if metrics["depth"].get("median_scaled") else "") + ")",
                               "rows": [[d.get(k) for k in keys]], "header": keys, "left": 0})
            for kind in ("mesh", "points"):
                if kind in metrics:
                    rows = [[thr] + [m[k] for k in ("accuracy", "completeness", "precision", "recall", "fscore")]
                            for thr, m in metrics[kind].items()]
                    tables.append({"title": f"{'Mesh' if kind == 'mesh' else 'Point cloud'} vs GT mesh", "rows": rows,
                                   "header": ["threshold", "accuracy", "completeness", "precision", "recall", "F-score"],
                                   "left": 1})
            m_ctx = {"alignment": metrics.get("alignment"), "tables": tables}
        ctx["metrics"] = m_ctx

        # SfM, timings, fusion
        ctx["sfm_text"] = format_summary(sfm_summary) if sfm_summary else ""
        ctx["sfm_rows"] = [[k, v] for k, v in (sfm_summary or {}).get("reconstruction", {}).items()]
        ctx["timings"] = [[k, v.get("seconds"), "cached" if v.get("cached") else "run"] for k, v in stages.items()]
        rows = []
        if fusion_stats:
            keep = ("method", "device", "voxel_size", "truncation", "depth_max", "blocks", "chunks", "volume_mb",
                    "floater_vertices_removed", "vertices", "triangles", "points", "kept_fraction")
            for name, st in fusion_stats.items():
                rows += [[f"{name}.{k}", st[k]] for k in keep if k in st]
        ctx["fusion_rows"] = rows

        # views
        idx = _pick(len(views), opt.max_views)
        per_view = (metrics or {}).get("depth", {}).get("views", {})
        vctx = []
        for i in tqdm(idx, desc="report", unit="view", disable=not progress, leave=False):
            v = views[i]
            figs, info = [], []
            try:
                img = to_uint8(read_rgb(image_dir / v.name))
            except ValueError:
                img = np.zeros((v.height, v.width, 3), np.uint8)
            figs.append({"caption": "image", "src": assets.add(f"{i:05d}_image", img), "bar": None})
            depth = None
            if is_finished(work_dir, v.name):
                depth = read_depth_file(depth_files(work_dir, v.name).depth)
            valid = depth > 0 if depth is not None else None
            lo, hi = color_range(depth, valid) if depth is not None else (None, None)
            sp = sparse_path(work_dir, v.name)
            if sp.is_file():
                vp = load_view_points(sp)
                info.append(f"{len(vp)} SfM points")
                if lo is None:
                    lo, hi = color_range(vp.z)
                figs.append({"caption": "SfM points (coloured by depth)",
                             "src": assets.add(f"{i:05d}_points", draw_points(img, vp.u, vp.v, vp.z, vmin=lo, vmax=hi)),
                             "bar": _bar("turbo", lo, hi, "depth (SfM units)")})
            if depth is not None:
                f = depth_files(work_dir, v.name)
                figs.append({"caption": "depth", "src": assets.add(f"{i:05d}_depth", colorize(depth, valid, lo, hi)),
                             "bar": _bar("turbo", lo, hi, "depth (SfM units)")})
                info.append(f"{100 * valid.mean():.0f} % pixels with depth")
                if f.uncertainty.is_file():
                    u = read_depth_file(f.uncertainty)
                    ulo, uhi = color_range(u, valid)
                    figs.append({"caption": "uncertainty", "src": assets.add(f"{i:05d}_uncertainty",
                                                                            colorize(u, valid, ulo, uhi, cmap="magma")),
                                 "bar": _bar("magma", ulo, uhi, "uncertainty (SfM units)")})
                g = load_gt_depth(gt, v.name, gt_depth_scale) if gt is not None else None
                if g is not None:
                    s = gt_scale if gt_scale is not None else 1.0
                    p = depth_pair(depth, g, s)
                    if gt_scale is None:
                        m = (p > 0) & (g > 0)
                        p = p * (np.median(g[m]) / np.median(p[m])) if m.any() else p
                    ok = (p > 0) & (g > 0)
                    err = np.abs(p - g) / np.maximum(g, 1e-9)
                    figs.append({"caption": "relative error vs GT depth",
                                 "src": assets.add(f"{i:05d}_error", colorize(err, ok, 0.0, 0.2, cmap="inferno")),
                                 "bar": _bar("inferno", 0.0, 0.2, "|d - gt| / gt", percent=True)})
            else:
                info.append("no depth")
            if v.name in per_view:
                m = per_view[v.name]
                info.append(f"AbsRel {_fmt(m['abs_rel'], 3)}, RMSE {_fmt(m['rmse'], 3)}, \u03b41 {_fmt(m['delta1'], 3)}")
            vctx.append({"name": v.name, "info": info, "figs": figs})
        ctx["views"], ctx["num_views"] = vctx, len(views)
        page = _environment().get_template("report.html.j2").render(**ctx)

        # swap the assets in, then write the page atomically
        if not opt.embed_images:
            if folder.exists():
                shutil.rmtree(folder)
            tmp_folder.rename(folder)
        elif folder.exists():
            shutil.rmtree(folder)
        with atomic_open(out_path, "w", encoding="utf-8") as fh:
            fh.write(page)
    finally:
        if tmp_folder.exists():
            shutil.rmtree(tmp_folder, ignore_errors=True)
    return out_path
