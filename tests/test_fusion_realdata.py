"""Real captures (../shared/data; skipped when absent): the baseline reconstruction against reference meshes.

The scenes' SfM results are kept in pytest's cache folder (.pytest_cache/d/...) between runs, so a rerun
only recomputes depth, fusion and evaluation; fountain's is the session's ``fountain_sfm`` (the one SfM of
that capture, shared with tests/test_sfm_realdata.py).  Run with ``-s`` to see the figures.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from tests.conftest import shared_dataset
from tests.helpers.shared import copy_sfm_work

pytestmark = pytest.mark.realdata


def _scene(request, name: str, fmt: str, src_arg) -> Path:
    from murre.scene.importers import import_scene

    root = Path(request.config.cache.mkdir(f"murre-{name}"))
    scene = root / "scene"
    if not (scene / "sparse" / "0").is_dir():
        if scene.exists():
            shutil.rmtree(scene)
        import_scene(fmt, src_arg, scene)
    return scene


def _print_table(title: str, metrics: dict) -> None:
    print(f"\n{title}")
    print(f"{'threshold':>10} {'accuracy':>9} {'complete':>9} {'precision':>9} {'recall':>7} {'F':>6}")
    for thr, m in metrics.items():
        print(f"{thr:>10} {m['accuracy']:>9.4f} {m['completeness']:>9.4f} {m['precision']:>9.3f} {m['recall']:>7.3f} "
              f"{m['fscore']:>6.3f}")


def test_fountain_baseline_mesh_fscore(fountain_sfm, tmp_path):
    """Takes > 20 s: depth, a 1 cm TSDF and the evaluation of 33 real views (the SfM is the session's)."""
    from murre.reconstruct import load_config, reconstruct

    src, scene, _ = fountain_sfm
    work = copy_sfm_work(scene / "murre", tmp_path / "work")  # the shared scene stays as it is
    res = reconstruct(scene, load_config([
        "progress=false", "fusion.method=tsdf", "fusion.tsdf.voxel_size=0.01", "report.enabled=false",
        f"evaluation.gt_mesh={src / 'mesh.ply'}", "evaluation.thresholds=[0.02,0.05]", f"work_dir={work}"]),
        log=lambda s: None)
    assert res.is_baseline and res.summary["registered"] == 33
    assert res.stages["sfm"]["cached"]  # the session's SfM, not a second one
    m = res.metrics["mesh"]
    _print_table("fountain_small, known poses, KNN baseline depth, TSDF 1 cm, cropped to mesh.ply's box", m)
    assert m["0.02"]["fscore"] >= 0.70
    assert m["0.05"]["fscore"] >= 0.85


def test_redkitchen_baseline_vs_sensor_reference(request):
    """Takes > 20 s on a fresh clone: SfM of 50 real frames, a TSDF of the sensor depth as the reference and the
    reconstruction at 2 cm (the scene and the reference are kept in pytest's cache for the next session)."""
    from murre.reconstruct import load_config, reconstruct
    from murre.reconstruct.bench_sfm import sensor_reference

    src = shared_dataset("redkitchen")
    scene = _scene(request, "redkitchen", "7scenes", src)
    ref = sensor_reference(src, scene.parent / "reference" / "sensor_tsdf.ply", voxel=0.02)
    res = reconstruct(scene, load_config([
        "progress=false", "fusion.method=tsdf", "fusion.tsdf.voxel_size=0.02", "report.enabled=false",
        f"evaluation.gt_mesh={ref}", "evaluation.thresholds=[0.05]", "force=[depth,fusion,evaluation]"]),
        log=lambda s: None)
    m = res.metrics["mesh"]
    _print_table("redkitchen (50 frames), known poses, KNN baseline depth vs TSDF of the sensor depth", m)
    assert res.summary["registered"] == 50
    assert m["0.05"]["fscore"] > 0.15
