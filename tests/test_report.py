"""report.html: contents (3D view, camera layout, colour bars, links), files beside it or embedded, and
rendering in headless Chromium with the network off (skipped when no Chromium is installed): the 3D canvas
is drawn (pixels of the cameras' colour in it), no script error, no broken image; a screenshot is kept."""
from __future__ import annotations

import json
import re
import shutil
import subprocess

import numpy as np
import pytest

from murre.reconstruct import load_config, reconstruct
from murre.scene.synthetic import SyntheticSceneConfig, generate_scene

FAST = ["fusion=coarse", "evaluation.num_samples=30000", "progress=false"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    scene = tmp_path_factory.mktemp("report") / "scene"
    generate_scene(scene, SyntheticSceneConfig(seed=2, kind="object", num_views=6, width=224, height=168,
                                               write_known_cameras=True))
    return scene, reconstruct(scene, load_config(FAST), log=lambda s: None)


def _srcs(html: str) -> list[str]:
    return re.findall(r'<img src="([^"]+)"', html)


def test_report_sections_and_per_view_images(run):
    scene, res = run
    html = res.report_path.read_text()
    for section in ("3D view", "Camera layout", "Outputs", "Metrics", "SfM", "Timings", "Views (6 of 6)",
                    "BASELINE DEPTH"):
        assert section in html, section
    srcs = _srcs(html)
    # the camera layout, then per view: image, SfM points, depth, uncertainty (baseline knn_spread), error vs GT
    assert len(srcs) == 1 + 6 * 5 and srcs[0].endswith("camera_layout.png")
    for kind in ("image", "points", "depth", "uncertainty", "error"):
        assert sum(f"_{kind}.jpg" in s for s in srcs) == 6, kind
    assert all((res.report_path.parent / s).is_file() for s in srcs)
    assert "F-score" in html and "AbsRel" in html
    for stage in ("sfm", "depth", "fusion", "evaluation"):
        assert f'<td class="l">{stage}</td>' in html
    # a colour bar with its range under every map: 4 maps per view
    bars = re.findall(r'<div class="cbar" style="background:linear-gradient[^"]+"></div><div class="cbar-labels">'
                      r'<span>([^<]+)</span><span>([^<]+)</span><span>([^<]+)</span>', html)
    assert len(bars) == 6 * 4
    assert sum(u == "depth (SfM units)" for _, u, _ in bars) == 12 and ("0 %", "|d - gt| / gt", "20 %") in bars
    for lo, unit, hi in bars:
        if unit.startswith("depth"):
            assert 0 < float(lo) < float(hi)
    # links to the outputs (relative, existing)
    hrefs = re.findall(r'<a href="([^"]+)"', html)
    for name in ("mesh.ply", "points.ply", "metrics.json", "run.json"):
        assert name in hrefs and (res.report_path.parent / name).is_file()
    assert "format=nerfstudio" in html
    # the 3D figure: the mesh decimated to the option's cap, the cameras, the SfM points
    fig = json.loads(re.search(r'<script type="application/json" id="scene3d-data">(.*?)</script>', html, re.S).group(1))
    kinds = [t["type"] for t in fig["data"]]
    assert kinds[0] == "mesh3d" and kinds.count("scatter3d") == 3
    assert any(t.get("name", "").startswith("cameras (6)") for t in fig["data"])


def test_report_embedded_images_decimation_and_export_links(run, tmp_path):
    from murre.export import export
    from murre.reconstruct.report import ReportOptions, write_report
    from murre.scene import views_from_reconstruction
    from murre.sfm import load_sfm

    scene, res = run
    work = tmp_path / "w"
    shutil.copytree(res.work_dir, work)
    shutil.rmtree(work / "report_files")
    export(work, "depth", log=lambda s: None)
    views = views_from_reconstruction(load_sfm(work).reconstruction)
    out = write_report(work / "single.html", work_dir=work, scene_dir=scene, title="t & <b>", source_note="note",
                       is_baseline=False, sfm_summary={}, stages={}, metrics=None, fusion_stats=None, views=views,
                       options=ReportOptions(embed_images=True, max_views=2, max_triangles=500), progress=False)
    html = out.read_text()
    assert "t &amp; &lt;b&gt;" in html and "Views (2 of 6)" in html
    srcs = _srcs(html)
    assert all(s.startswith("data:image/") for s in srcs) and len(srcs) >= 9
    assert srcs[0].startswith("data:image/png;base64,")  # the camera layout
    assert not (work / "report_files").exists()
    fig = json.loads(re.search(r'id="scene3d-data">(.*?)</script>', html, re.S).group(1))
    mesh = fig["data"][0]
    import base64

    n_tri = len(base64.b64decode(mesh["i"]["bdata"])) // np.dtype(mesh["i"]["dtype"]).itemsize
    assert 0 < n_tri <= 500 and "of " in mesh["name"]
    assert 'href="export/depth/sfm"' in html  # the export found by its manifest
    with pytest.raises(ValueError, match="max_triangles"):
        ReportOptions(max_triangles=10 ** 6).validate()


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        p = shutil.which(name)
        if p:
            return p
    return None


# headless, network off (no proxy reachable, no name resolves), software WebGL (SwiftShader)
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage", "--use-angle=swiftshader",
         "--enable-unsafe-swiftshader", "--proxy-server=127.0.0.1:9", "--host-resolver-rules=MAP * ~NOTFOUND",
         "--hide-scrollbars", "--window-size=1200,1000", "--virtual-time-budget=20000", "--enable-logging=stderr",
         "--v=0"]


def test_report_renders_in_headless_chromium(run, tmp_path):
    """Loads the page twice (the DOM after the scripts ran, then a screenshot of the same window) -- about
    20 s of Chromium with software WebGL."""
    import cv2

    exe = _chromium()
    if exe is None:
        pytest.skip("no Chromium binary (chromium, chromium-browser, google-chrome) on PATH: "
                    "apt-get install chromium (scripts/setup_env.sh does when run as root)")
    scene, res = run
    url = res.report_path.resolve().as_uri()
    r = subprocess.run([exe, *FLAGS, f"--user-data-dir={tmp_path / 'profile'}", "--dump-dom", url],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:]
    body = re.search(r"<body[^>]*data-images=[^>]*>", r.stdout)
    assert body, r.stdout[-500:]
    attrs = dict(re.findall(r'([\w-]+)="([^"]*)"', body.group(0)))
    assert attrs["data-images"] == "31" and attrs["data-images-broken"] == "0"
    assert attrs["data-scene3d"] == "ok", attrs
    assert json.loads(attrs["data-console-errors"].replace("&quot;", '"')) == []
    console = [ln for ln in r.stderr.splitlines() if "CONSOLE" in ln and re.search(r"error|uncaught", ln, re.I)]
    assert not console, console
    x, y, w, h = map(int, attrs["data-scene3d-rect"].split(","))
    shot = tmp_path / "shot.png"
    r = subprocess.run([exe, *FLAGS, f"--user-data-dir={tmp_path / 'profile2'}", f"--screenshot={shot}", url],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0 and shot.is_file(), r.stderr[-2000:]
    img = cv2.imread(str(shot))[:, :, ::-1]
    assert y + h <= img.shape[0], "the 3D view is below the screenshot's window"
    view = img[y + 2:y + h - 2, x + 2:x + w - 2].astype(int)
    background = np.array([255, 255, 255])
    drawn = np.abs(view - background).sum(-1) > 30
    inner = drawn[h // 5: -h // 5, w // 5: -w // 5]  # away from the legend and the mode bar
    red = (view[..., 0] > 170) & (view[..., 1] < 90) & (view[..., 2] < 90)  # the frusta (#d62728)
    assert inner.mean() > 0.02 and red.sum() > 50, (inner.mean(), red.sum())
