"""SfM on real captures in ../shared/data (skipped when absent); run with -s for the figures.

Targets (issue 16): DTU scan24 restricted to views 22/25/28 with known poses: >= 1000 triangulated points
per view with sfm.matcher=dense, >= 100 with SIFT, mean reprojection error <= 1 px; fountain_small: median
relative error of the sparse depth vs the sensor depth <= 2 % with both; the synthetic scenes' error
distribution with both.
"""
import os
import platform
import time

import cv2
import numpy as np
import pytest

from murre.core.geometry import apply_similarity, umeyama
from murre.depth.conditioning import build_conditioning
from murre.depth.sparse import load_view_points, sparse_path
from murre.scene import KnownView, read_model, views_from_reconstruction, write_known_model
from murre.scene.importers import import_scene
from murre.sfm import SfmOptions, load_sfm, run_sfm
from tests.conftest import shared_dataset

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def fountain(fountain_sfm):
    return fountain_sfm


def test_fountain_triangulation_from_known_poses(fountain):
    src, scene, res = fountain
    rec = res.reconstruction
    r = res.summary["reconstruction"]
    assert r["registered_images"] == r["total_images"] == 33
    # poses unchanged by triangulation
    known = {v.name: v.cam_from_world for v in views_from_reconstruction(read_model(scene / "sparse" / "0"))}
    for v in views_from_reconstruction(rec):
        np.testing.assert_allclose(v.cam_from_world, known[v.name], atol=1e-9)
    names = sorted(p.name for p in (src / "image").iterdir())
    depth_files = sorted((src / "depth").iterdir())  # pairs with the images by sorted order
    px, rel, absrel = [], [], []
    for name, dpath in zip(names, depth_files):
        gt = cv2.imread(str(dpath), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0
        vp = load_view_points(sparse_path(res.work_dir, name))
        depth, valid = vp.rasterize()
        px.append(valid.sum())
        m = valid & (gt > 0)
        rel.append(np.abs(depth[m] - gt[m]) / gt[m])
        c = build_conditioning(depth, valid, knn_k=3)
        dense = c.normalization.denormalize(c.dense)
        g = gt > 0
        absrel.append(np.mean(np.abs(dense[g] - gt[g]) / gt[g]))
    px, med, ar = float(np.mean(px)), float(np.median(np.concatenate(rel))), float(np.mean(absrel))
    print(f"\nfountain (SIFT defaults): {px:.0f} sparse px/view, median rel. error {100 * med:.2f} %, "
          f"densified AbsRel {ar:.3f}; {_seconds_per_view(res):.2f} s/view on {_cpu()}")
    assert px >= 1000
    assert med <= 0.02
    assert ar <= 0.08


def test_fountain_second_run_is_cached(fountain, tmp_path):
    """Takes > 20 s: matching and triangulating the 33 real views again (sequential matcher) is the point."""
    src, scene, res = fountain
    again = run_sfm(scene, SfmOptions(), log=lambda s: None)
    assert all(st.get("cached") for st in again.summary["stages"].values())
    assert load_sfm(res.work_dir).model_dir == res.model_dir
    # a changed option re-runs matching and what follows, not the features (in a copy: the
    # session-wide fountain scene must stay as it is)
    import shutil
    copy = tmp_path / "fountain_copy"
    shutil.copytree(scene, copy, symlinks=True)
    seq = run_sfm(copy, SfmOptions(matcher="sequential"), log=lambda s: None)
    st = seq.summary["stages"]
    assert st["features"].get("cached") and not st["matching"].get("cached")
    assert seq.summary["reconstruction"]["points"] > 5000


def test_middlebury_temple_from_images_alone(tmp_path):
    """Incremental mapping of 16 real views from the images alone (no known poses: nothing to share)."""
    src = shared_dataset("middlebury_temple_sparse")
    gt_scene = tmp_path / "gt"
    import_scene("middlebury", src / "templeSR_par.txt", gt_scene)
    scene = tmp_path / "scene"
    (scene / "images").mkdir(parents=True)
    for p in sorted(src.glob("*.png")):
        (scene / "images" / p.name).symlink_to(p)
    res = run_sfm(scene, SfmOptions(), log=lambda s: None)
    rec = res.reconstruction
    assert res.summary["mode"] == "incremental mapping"
    assert all(c.model.name in ("PINHOLE", "SIMPLE_PINHOLE") for c in rec.cameras.values())  # undistorted
    assert (res.image_dir / "templeSR0001.png").exists() or len(list(res.image_dir.iterdir())) >= 13
    gt = {v.name: v.center for v in views_from_reconstruction(read_model(gt_scene / "sparse" / "0"))}
    est = {v.name: v.center for v in views_from_reconstruction(rec)}
    names = sorted(est)
    A, B = np.array([est[n] for n in names]), np.array([gt[n] for n in names])
    s, R, t = umeyama(A, B)
    err = np.linalg.norm(apply_similarity(s, R, t, A) - B, axis=1)
    G = np.array(list(gt.values()))
    radius = float(np.median(np.linalg.norm(G - G.mean(0), axis=1)))
    rel = float(np.median(err) / radius)
    print(f"temple: {len(names)}/16 registered, median camera-centre error {100 * rel:.2f} % of the ring radius")
    assert len(names) >= 13
    assert rel <= 0.02


# ------------------------------------------------------------------------------------------ issue 16
def _cpu() -> str:
    model, flags = platform.processor() or "?", set()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
            elif line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return (f"{model} ({'AMX' if 'amx_tile' in flags else 'no AMX'}, "
            f"{'AVX-512' if 'avx512f' in flags else 'no AVX-512'}, {os.cpu_count()} CPUs)")


def _seconds_per_view(res) -> float:
    return float(res.summary["seconds_per_view"])


def _sparse_vs_depth(work_dir, names, depth_of) -> tuple[np.ndarray, float]:
    """Relative errors of the rasterised sparse depth against a reference depth, and sparse px per view."""
    rel, px = [], []
    for name in names:
        d, m = load_view_points(sparse_path(work_dir, name)).rasterize()
        g = depth_of(name)
        px.append(m.sum())
        m &= g > 0
        rel.append(np.abs(d[m] - g[m]) / g[m])
    return np.concatenate(rel), float(np.mean(px))


def _distribution(rel: np.ndarray) -> str:
    p = np.percentile(rel, [50, 90, 99]) * 100
    return f"median {p[0]:.2f} %, p90 {p[1]:.2f} %, p99 {p[2]:.2f} %, > 5 %: {100 * np.mean(rel > 0.05):.2f} % of pixels"


def _run(scene, work, **kw):
    t0 = time.perf_counter()
    res = run_sfm(scene, SfmOptions(**kw), work_dir=work, log=lambda s: None)
    return res, time.perf_counter() - t0


def test_fountain_dense_matcher(fountain, tmp_path):
    """The dense matcher (rectified SGBM per pair) on every other view of the capture (17 of 33, the same
    ring at twice the baseline): every view registered, the sparse depth within 2 % of the sensor's (median)
    and at least twice as many sparse pixels per view as SIFT on all 33.  The whole capture (164 pairs, 3x
    the time) is scripts/bench_sfm.py's (docs/measurements/sfm.md)."""
    src, scene, sift = fountain
    views = views_from_reconstruction(read_model(scene / "sparse" / "0"))[::2]
    half = tmp_path / "half"
    (half / "images").mkdir(parents=True)
    for v in views:
        (half / "images" / v.name).symlink_to((scene / "images" / v.name).resolve())
    write_known_model(half, [KnownView(v.name, v.width, v.height, v.K, v.cam_from_world) for v in views])
    res, _ = _run(half, tmp_path / "dense", matcher="dense")
    names = [v.name for v in views]
    depth = dict(zip(sorted(p.name for p in (src / "image").iterdir()), sorted((src / "depth").iterdir())))
    rel, px = _sparse_vs_depth(res.work_dir, names,
                               lambda n: cv2.imread(str(depth[n]), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0)
    rel_s, px_s = _sparse_vs_depth(sift.work_dir, names,
                                   lambda n: cv2.imread(str(depth[n]), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000)
    st = res.summary["stages"]["matching"]["stats"]
    print(f"\nfountain dense, {len(names)} views: {px:.0f} sparse px/view ({st['pairs']} pairs), {_distribution(rel)}; "
          f"{_seconds_per_view(res):.2f} s/view on {_cpu()}")
    print(f"fountain SIFT (33 views), the same views: {px_s:.0f} sparse px/view, {_distribution(rel_s)}; "
          f"{_seconds_per_view(sift):.2f} s/view")
    assert len(names) == 17 and res.summary["reconstruction"]["registered_images"] == 17
    assert np.median(rel) <= 0.02
    assert px >= 2 * px_s


@pytest.fixture(scope="module")
def dtu3(tmp_path_factory):
    """DTU scan24 (MonoSDF crops), the paper's 3 views 22/25/28, imported as a new user would."""
    from murre.scene import write_known_model
    from murre.scene.importers import import_cameras, populate_scene_images

    src = shared_dataset("dtu_scan24_monosdf")
    scene = tmp_path_factory.mktemp("dtu24")
    views = import_cameras("monosdf", src / "cameras.npz", image_dir=src, source_size=(1600, 1200))
    names = sorted(v.name for v in views)
    keep = [names[i] for i in (22, 25, 28)]
    views = [v for v in views if v.name in keep]
    write_known_model(scene, views)
    populate_scene_images(scene, views, src)
    sift, t_sift = _run(scene, scene / "murre_sift")
    dense, t_dense = _run(scene, scene / "murre_dense", matcher="dense")
    return keep, sift, dense


def test_dtu_three_views_point_targets(dtu3):
    names, sift, dense = dtu3
    for label, res, target in (("SIFT", sift, 100), ("dense", dense, 1000)):
        r = res.summary["reconstruction"]
        per_view = [len(load_view_points(sparse_path(res.work_dir, n))) for n in names]
        print(f"\nDTU scan24 views 22/25/28, {label}: {r['points']} points, {r['mean_observations_per_image']:.0f} per "
              f"view ({', '.join(map(str, per_view))}), mean track {r['mean_track_length']:.2f}, reprojection error "
              f"{r['mean_reprojection_error']:.3f} px; {_seconds_per_view(res):.2f} s/view on {_cpu()}")
        assert r["registered_images"] == 3
        assert r["mean_observations_per_image"] >= target
        assert min(per_view) > 0
        assert r["mean_reprojection_error"] <= 1.0


def test_dtu_sift_and_dense_depths_agree(dtu3):
    """No ground truth in the MonoSDF crops: the two independent matchers must agree where both have points."""
    from scipy.spatial import cKDTree

    names, sift, dense = dtu3
    rel = []
    for n in names:
        s = load_view_points(sparse_path(sift.work_dir, n))
        d = load_view_points(sparse_path(dense.work_dir, n))
        dist, idx = cKDTree(np.c_[d.u, d.v]).query(np.c_[s.u, s.v], k=4, distance_upper_bound=4.0)
        ok = np.isfinite(dist).all(1)
        ref = np.median(d.z[np.where(ok[:, None], idx, 0)], axis=1)[ok]
        rel.append(np.abs(s.z[ok] - ref) / ref)
    rel = np.concatenate(rel)
    print(f"\nDTU SIFT vs dense depth at {len(rel)} shared points: {_distribution(rel)}")
    assert len(rel) >= 50
    assert np.median(rel) < 0.01 and np.mean(rel > 0.05) < 0.05


@pytest.mark.parametrize("kind, views, arc", [("object", 8, 360.0), ("object", 3, 105.0)])
def test_synthetic_error_distribution_both_modes(tmp_path, kind, views, arc):
    """murre.scene.synthetic scenes with exact depth: the error distribution of the sparse points, SIFT and dense."""
    from murre.scene.synthetic import SyntheticSceneConfig, generate_scene

    syn = generate_scene(tmp_path / "s", SyntheticSceneConfig(seed=3 if views > 3 else 7, kind=kind, num_views=views,
                                                              arc_deg=arc, write_known_cameras=True))
    names = [v.name for v in syn.views]
    out = {}
    for mode, kw in (("SIFT", {}), ("dense", {"matcher": "dense"})):
        res, _ = _run(syn.root, tmp_path / mode, **kw)
        rel, px = _sparse_vs_depth(res.work_dir, names, syn.load_depth)
        out[mode] = (rel, px)
        print(f"\nsynthetic {kind}, {views} views, {mode}: {px:.0f} sparse px/view, {_distribution(rel)}; "
              f"{_seconds_per_view(res):.2f} s/view")
    for rel, _ in out.values():
        assert np.median(rel) < 0.01 and np.mean(rel > 0.05) < 0.02
    assert out["dense"][1] > 2 * out["SIFT"][1]
