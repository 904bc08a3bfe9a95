"""SfM on real captures in ../shared/data (skipped when absent)."""
import cv2
import numpy as np
import pytest

from murre.conditioning import build_conditioning
from murre.geometry import apply_similarity, umeyama
from murre.io.importers import import_scene
from murre.scene import read_model, views_from_reconstruction
from murre.sfm import SfmOptions, load_sfm, run_sfm
from murre.sparse import load_view_points, sparse_path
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
        c = build_conditioning(depth, valid, k=3)
        dense = c.normalization.denormalize(c.dense)
        g = gt > 0
        absrel.append(np.mean(np.abs(dense[g] - gt[g]) / gt[g]))
    px, med, ar = float(np.mean(px)), float(np.median(np.concatenate(rel))), float(np.mean(absrel))
    print(f"fountain: {px:.0f} sparse px/view, median rel. error {100 * med:.2f} %, densified AbsRel {ar:.3f}")
    assert px >= 1000
    assert med <= 0.03
    assert ar <= 0.08


def test_fountain_second_run_is_cached(fountain):
    src, scene, res = fountain
    again = run_sfm(scene, SfmOptions(), log=lambda s: None)
    assert all(st.get("cached") for st in again.summary["stages"].values())
    assert load_sfm(res.work_dir).model_dir == res.model_dir
    # a changed option re-runs matching and what follows, not the features (in a copy: the
    # session-wide fountain scene must stay as it is)
    import shutil
    copy = res.work_dir.parent.parent / "fountain_copy"
    shutil.copytree(scene, copy, symlinks=True)
    seq = run_sfm(copy, SfmOptions(matcher="sequential"), log=lambda s: None)
    st = seq.summary["stages"]
    assert st["features"].get("cached") and not st["matching"].get("cached")
    assert seq.summary["reconstruction"]["points"] > 5000


def test_middlebury_temple_from_images_alone(tmp_path):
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
