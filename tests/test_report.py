"""report.html: contents, files beside it or embedded, and rendering in headless Chromium (skipped if absent)."""
from __future__ import annotations

import re
import shutil
import subprocess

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
    return re.findall(r"<img src='([^']+)'", html)


def test_report_sections_and_per_view_images(run):
    scene, res = run
    html = res.report_path.read_text()
    for section in ("Metrics", "SfM", "Timings", "Views (6 of 6)", "BASELINE DEPTH"):
        assert section in html, section
    srcs = _srcs(html)
    # per view: image, SfM points, depth, uncertainty (baseline knn_spread), error vs GT depth
    assert len(srcs) == 6 * 5
    for kind in ("image", "points", "depth", "uncertainty", "error"):
        assert sum(f"_{kind}.jpg" in s for s in srcs) == 6, kind
    assert all((res.report_path.parent / s).is_file() for s in srcs)
    assert "F-score" in html and "AbsRel" in html
    for stage in ("sfm", "depth", "fusion", "evaluation"):
        assert f"<td class='l'>{stage}</td>" in html


def test_report_embedded_images(run, tmp_path):
    from murre.reconstruct.report import ReportOptions, write_report
    from murre.scene import views_from_reconstruction
    from murre.sfm import load_sfm

    scene, res = run
    work = tmp_path / "w"
    shutil.copytree(res.work_dir, work)
    shutil.rmtree(work / "report_files")
    views = views_from_reconstruction(load_sfm(work).reconstruction)
    out = write_report(work / "single.html", work_dir=work, scene_dir=scene, title="t & <b>", source_note="note",
                       is_baseline=False, sfm_summary={}, stages={}, metrics=None, fusion_stats=None, views=views,
                       options=ReportOptions(embed_images=True, max_views=2), progress=False)
    html = out.read_text()
    assert "t &amp; &lt;b&gt;" in html and "Views (2 of 6)" in html
    assert all(s.startswith("data:image/jpeg;base64,") for s in _srcs(html)) and len(_srcs(html)) >= 8
    assert not (work / "report_files").exists()


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        p = shutil.which(name)
        if p:
            return p
    return None


def test_report_renders_in_headless_chromium(run, tmp_path):
    exe = _chromium()
    if exe is None:
        pytest.skip("headless Chromium not installed (Debian package: chromium)")
    scene, res = run
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
           f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=10000", "--dump-dom",
           res.report_path.resolve().as_uri()]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    body = re.search(r"<body[^>]*>", r.stdout)
    assert body, r.stdout[:500]
    n = int(re.search(r'data-images="(\d+)"', body.group(0)).group(1))
    broken = int(re.search(r'data-images-broken="(\d+)"', body.group(0)).group(1))
    assert n == 30 and broken == 0
    shot = tmp_path / "shot.png"
    r = subprocess.run([exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                        f"--user-data-dir={tmp_path / 'profile2'}", f"--screenshot={shot}", "--window-size=1200,1600",
                        res.report_path.resolve().as_uri()], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and shot.is_file() and shot.stat().st_size > 20_000
