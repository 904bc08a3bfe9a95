"""``report.html``: one self-contained page per reconstruction.

Per view: the image, its SfM points over it, the coloured depth, the uncertainty (when the depth source
wrote one) and the relative error against the GT depth (when the scene has it); then the SfM summary,
the metrics table and the timings per stage.  Images are JPEG thumbnails in ``report_files/`` beside the
page (``embed_images=True`` puts them into the HTML as data URIs instead).  A tiny script marks
``<body data-images-broken="N">`` once the page has loaded, which the tests read back from Chromium.
"""
from __future__ import annotations

import base64
import html
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from murre.core.atomic import OutputError, apply_default_mode, atomic_open, os_error_message
from murre.core.vis import colorize, draw_points
from murre.depth.predict import depth_files, is_finished
from murre.depth.sparse import load_view_points, sparse_path
from murre.evaluation.scene import depth_pair, load_gt_depth
from murre.fusion.views import read_depth_file
from murre.scene.images import read_rgb, to_uint8
from murre.sfm import format_summary, load_sfm

__all__ = ["ReportOptions", "write_report"]


@dataclass
class ReportOptions:
    enabled: bool = True
    max_views: int | None = None  # views shown (evenly spread); None: all
    thumb_width: int = 320
    embed_images: bool = False
    jpeg_quality: int = 85

    def validate(self) -> None:
        if self.max_views is not None and self.max_views < 1:
            raise ValueError(f"report.max_views must be >= 1 or null, got {self.max_views!r}")
        if self.thumb_width < 16:
            raise ValueError(f"report.thumb_width must be >= 16, got {self.thumb_width!r}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"report.jpeg_quality must be in [1, 100], got {self.jpeg_quality!r}")


_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:24px;color:#222;background:#fafafa}
h1{font-size:22px;margin:0 0 8px} h2{font-size:18px;margin:28px 0 8px;border-bottom:1px solid #ddd}
table{border-collapse:collapse;margin:6px 0 12px;font-size:13px;background:#fff}
td,th{border:1px solid #ddd;padding:4px 8px;text-align:right} th{background:#f0f0f0} td.l,th.l{text-align:left}
.banner{background:#fff3cd;border:1px solid #e0b252;padding:10px 14px;margin:10px 0;font-weight:600}
.ok{background:#e8f5e9;border:1px solid #8bc34a;padding:10px 14px;margin:10px 0}
.view{background:#fff;border:1px solid #ddd;margin:10px 0;padding:8px}
.view .imgs{display:flex;flex-wrap:wrap;gap:6px} figure{margin:0} figcaption{font-size:11px;color:#555}
.view img{display:block;width:220px;height:auto} .name{font-weight:600;font-size:13px;word-break:break-all}
pre{background:#fff;border:1px solid #ddd;padding:8px;font-size:12px;white-space:pre-wrap}
.small{font-size:12px;color:#555}
"""

_JS = """
window.addEventListener('load', function () {
  var imgs = document.querySelectorAll('img'), broken = 0;
  for (var i = 0; i < imgs.length; i++) { if (!imgs[i].complete || imgs[i].naturalWidth === 0) broken++; }
  document.body.setAttribute('data-images', String(imgs.length));
  document.body.setAttribute('data-images-broken', String(broken));
});
"""


def _esc(x) -> str:
    return html.escape(str(x), quote=True)


def _fmt(v, digits=4) -> str:
    if isinstance(v, bool) or v is None:
        return _esc(v)
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        if not np.isfinite(v):
            return "-"
        return f"{v:.{digits}g}"
    return _esc(v)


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


def _table(rows: Sequence[Sequence], header: Sequence[str] | None = None, left_cols: int = 1) -> str:
    out = ["<table>"]
    if header:
        out.append("<tr>" + "".join(f"<th class='{'l' if i < left_cols else ''}'>{_esc(h)}</th>"
                                    for i, h in enumerate(header)) + "</tr>")
    for r in rows:
        out.append("<tr>" + "".join(f"<td class='{'l' if i < left_cols else ''}'>{_fmt(c)}</td>"
                                    for i, c in enumerate(r)) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def _pick(n: int, k: int | None) -> list[int]:
    if k is None or k >= n:
        return list(range(n))
    return sorted(set(np.linspace(0, n - 1, k).round().astype(int).tolist()))


def write_report(out_path: Path | str, *, work_dir: Path | str, scene_dir: Path | str, title: str,
                 source_note: str, is_baseline: bool, sfm_summary: dict, stages: dict, metrics: dict | None,
                 fusion_stats: dict | None, views, gt=None, gt_scale: float | None = None, gt_depth_scale: float = 0.001,
                 options: ReportOptions | None = None, log: Callable[[str], None] = print,
                 progress: bool = True) -> Path:
    """Write ``out_path`` (and ``report_files/`` beside it).  ``views``: :class:`murre.scene.View` s."""
    from tqdm.auto import tqdm


    opt = options or ReportOptions()
    out_path = Path(out_path)
    work_dir = Path(work_dir)
    image_dir = load_sfm(work_dir).image_dir
    folder = out_path.parent / "report_files"
    try:
        tmp_folder = Path(tempfile.mkdtemp(prefix=".tmp_report_files.", dir=out_path.parent))
    except OSError as e:
        raise OutputError(os_error_message(e, folder, "cannot write")) from None
    try:
        apply_default_mode(tmp_folder, directory=True)
        assets = _Assets(tmp_folder, opt.embed_images, opt.jpeg_quality, opt.thumb_width, folder.name)
        parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{_esc(title)}</title>"
                 f"<style>{_CSS}</style><script>{_JS}</script></head><body>",
                 f"<h1>{_esc(title)}</h1>",
                 f"<div class='small'>scene {_esc(scene_dir)} &middot; work folder {_esc(work_dir)}</div>"]
        parts.append(f"<div class='{'banner' if is_baseline else 'ok'}'>{_esc(source_note)}</div>")

        # metrics
        parts.append("<h2>Metrics</h2>")
        if not metrics:
            parts.append("<p class='small'>No ground truth in the scene: nothing evaluated.</p>")
        else:
            al = metrics.get("alignment")
            if al:
                parts.append(f"<p class='small'>Reconstruction &rarr; GT frame: {_esc(al['source'])}, scale "
                             f"{_fmt(al['scale'])}, camera residual {_fmt(al['residual'])}</p>")
            if "depth" in metrics:
                d = metrics["depth"]["mean"]
                keys = ["abs_rel", "rmse", "delta1", "delta2", "delta3", "coverage"]
                parts.append("<b>Depth</b> (mean over views" + (", median-scaled" if metrics["depth"].get("median_scaled") else "")
                             + ")" + _table([[d.get(k) for k in keys]], keys, left_cols=0))
            for kind in ("mesh", "points"):
                if kind in metrics:
                    rows = [[thr] + [m[k] for k in ("accuracy", "completeness", "precision", "recall", "fscore")]
                            for thr, m in metrics[kind].items()]
                    parts.append(f"<b>{'Mesh' if kind == 'mesh' else 'Point cloud'}</b> vs GT mesh"
                                 + _table(rows, ["threshold", "accuracy", "completeness", "precision", "recall",
                                                 "F-score"]))

        # SfM
        parts.append("<h2>SfM</h2>")
        if sfm_summary:
            parts.append(f"<pre>{_esc(format_summary(sfm_summary))}</pre>")
            r = sfm_summary.get("reconstruction", {})
            parts.append(_table([[k, v] for k, v in r.items()], ["", "value"]))

        # timings
        parts.append("<h2>Timings</h2>")
        rows = [[k, v.get("seconds"), "cached" if v.get("cached") else "run"] for k, v in stages.items()]
        parts.append(_table(rows, ["stage", "seconds", ""]))
        if fusion_stats:
            keep = ("method", "device", "voxel_size", "truncation", "depth_max", "blocks", "chunks", "volume_mb",
                    "floater_vertices_removed", "vertices", "triangles", "points", "kept_fraction")
            rows = []
            for name, st in fusion_stats.items():
                rows += [[f"{name}.{k}", st[k]] for k in keep if k in st]
            parts.append("<b>Fusion</b>" + _table(rows, ["", "value"]))

        # views
        idx = _pick(len(views), opt.max_views)
        parts.append(f"<h2>Views ({len(idx)} of {len(views)})</h2>")
        per_view = (metrics or {}).get("depth", {}).get("views", {})
        for i in tqdm(idx, desc="report", unit="view", disable=not progress, leave=False):
            v = views[i]
            figs = []
            info = []
            try:
                img = to_uint8(read_rgb(image_dir / v.name))
            except ValueError:
                img = np.zeros((v.height, v.width, 3), np.uint8)
            figs.append(("image", assets.add(f"{i:05d}_image", img)))
            sp = sparse_path(work_dir, v.name)
            if sp.is_file():
                vp = load_view_points(sp)
                info.append(f"{len(vp)} SfM points")
                figs.append(("SfM points (coloured by depth)", assets.add(f"{i:05d}_points", draw_points(img, vp.u, vp.v, vp.z))))
            if is_finished(work_dir, v.name):
                f = depth_files(work_dir, v.name)
                depth = read_depth_file(f.depth)
                valid = depth > 0
                figs.append(("depth", assets.add(f"{i:05d}_depth", colorize(depth, valid))))
                info.append(f"{100 * valid.mean():.0f} % pixels with depth")
                if f.uncertainty.is_file():
                    u = read_depth_file(f.uncertainty)
                    figs.append(("uncertainty", assets.add(f"{i:05d}_uncertainty", colorize(u, valid, cmap="magma"))))
                g = load_gt_depth(gt, v.name, gt_depth_scale) if gt is not None else None
                if g is not None:
                    s = gt_scale if gt_scale is not None else 1.0
                    p = depth_pair(depth, g, s)
                    if gt_scale is None:
                        m = (p > 0) & (g > 0)
                        p = p * (np.median(g[m]) / np.median(p[m])) if m.any() else p
                    ok = (p > 0) & (g > 0)
                    err = np.abs(p - g) / np.maximum(g, 1e-9)
                    figs.append(("relative error vs GT (0-20 %)", assets.add(f"{i:05d}_error", colorize(err, ok, 0.0, 0.2, cmap="inferno"))))
            else:
                info.append("no depth")
            if v.name in per_view:
                m = per_view[v.name]
                info.append(f"AbsRel {_fmt(m['abs_rel'], 3)}, RMSE {_fmt(m['rmse'], 3)}, &delta;1 {_fmt(m['delta1'], 3)}")
            parts.append("<div class='view'><div class='name'>" + _esc(v.name) + "</div><div class='small'>"
                         + " &middot; ".join(info) + "</div><div class='imgs'>"
                         + "".join(f"<figure><img src='{_esc(src)}' alt='{_esc(cap)}'><figcaption>{_esc(cap)}"
                                   f"</figcaption></figure>" for cap, src in figs) + "</div></div>")
        parts.append("</body></html>")

        # swap the assets in, then write the page atomically
        if not opt.embed_images:
            if folder.exists():
                shutil.rmtree(folder)
            tmp_folder.rename(folder)
        elif folder.exists():
            shutil.rmtree(folder)
        with atomic_open(out_path, "w", encoding="utf-8") as fh:
            fh.write("\n".join(parts))
    finally:
        if tmp_folder.exists():
            shutil.rmtree(tmp_folder, ignore_errors=True)
    return out_path
