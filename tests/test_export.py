"""scripts/export.py / murre.export: each export read back by the consuming tool's own reader where one is
pip-installable (pycolmap for COLMAP, Open3D for the PLY nerfstudio loads), and the nerfstudio camera
conventions checked against an independent derivation (pycolmap's unprojection of the SfM model vs a
nerfstudio-convention ray written out in numpy)."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from murre.reconstruct import load_config, reconstruct
from murre.scene.synthetic import SyntheticSceneConfig, generate_scene

REPO = Path(__file__).resolve().parents[1]
FAST = ["fusion=coarse", "evaluation.num_samples=20000", "progress=false", "report.enabled=false"]


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    scene = tmp_path_factory.mktemp("export") / "scene"
    generate_scene(scene, SyntheticSceneConfig(seed=2, kind="object", num_views=6, width=224, height=168,
                                               write_known_cameras=True))
    res = reconstruct(scene, load_config(FAST), log=lambda s: None)
    return res.work_dir


def _copy(work, dst):
    """A copy of the whole scene folder (the SfM image folder is found relative to the work folder)."""
    shutil.copytree(work.parent, dst, symlinks=True)
    return dst / work.name


def _cli(*args):
    """scripts/export.py's main in this process (the subprocess test below covers the real command line)."""
    import contextlib
    import importlib.util
    import io
    import types

    spec = importlib.util.spec_from_file_location("export_cli", REPO / "scripts" / "export.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = mod.main([str(a) for a in args])
    return types.SimpleNamespace(returncode=rc, stderr=err.getvalue())


def _cli_process(*args):
    return subprocess.run([sys.executable, str(REPO / "scripts" / "export.py"), *map(str, args)],
                          capture_output=True, text=True, timeout=300)


def _sfm(work):
    import pycolmap

    return pycolmap.Reconstruction(str(work / "sfm" / "model"))


def _valid_pixels(depth, n=200, seed=0):
    rows, cols = np.nonzero(depth > 0)
    sel = np.random.default_rng(seed).choice(len(rows), min(n, len(rows)), replace=False)
    return rows[sel], cols[sel]


# ------------------------------------------------------------------------------------------ nerfstudio
def test_nerfstudio_conventions_from_outside(work, tmp_path):
    import open3d as o3d

    out = tmp_path / "ns"
    p = _cli(work, "--format", "nerfstudio", "--out", out, "--num-points", 5000)
    assert p.returncode == 0, p.stderr
    meta = json.loads((out / "transforms.json").read_text())
    rec = _sfm(work)
    by_name = {im.name: im for im in rec.images.values()}
    assert len(meta["frames"]) == len(by_name)
    assert all(k in meta for k in ("fl_x", "fl_y", "cx", "cy", "w", "h"))  # one camera: shared intrinsics
    scale = meta["depth_unit_scale_factor"]
    checked = 0
    for fr in meta["frames"]:
        name = Path(fr["file_path"]).relative_to("images").as_posix()
        assert (out / fr["file_path"]).is_file()
        im = by_name[name]
        cam = rec.cameras[im.camera_id]
        assert (meta["w"], meta["h"]) == (cam.width, cam.height)
        c2w = np.array(fr["transform_matrix"])
        assert c2w.shape == (4, 4) and np.allclose(c2w[3], [0, 0, 0, 1])
        assert np.linalg.det(c2w[:3, :3]) == pytest.approx(1.0, abs=1e-9)  # a rotation, not a reflection
        depth = np.load(out / fr["depth_file_path"])
        assert depth.dtype == np.float32 and depth.shape == (cam.height, cam.width)
        np.testing.assert_array_equal(depth, np.load(work / "depth" / f"{name}.npy"))
        rows, cols = _valid_pixels(depth)
        # expected: pycolmap unprojects each pixel centre (COLMAP: centre of pixel (c, r) at (c + .5, r + .5))
        xy = np.stack([cols + 0.5, rows + 0.5], 1).astype(np.float64)
        n = np.asarray(cam.cam_from_img(xy))
        Xc = np.concatenate([n, np.ones((len(n), 1))], 1) * depth[rows, cols, None]
        X_expected = np.asarray(im.cam_from_world().inverse() * Xc)
        # nerfstudio: ray through the pixel centre, OpenGL camera (+y up, looking down -z), z-depth
        d_gl = np.stack([(cols + 0.5 - meta["cx"]) / meta["fl_x"], -(rows + 0.5 - meta["cy"]) / meta["fl_y"],
                         -np.ones(len(rows))], 1)
        X_ns = (d_gl * (depth[rows, cols, None] * scale)) @ c2w[:3, :3].T + c2w[:3, 3]
        np.testing.assert_allclose(X_ns, X_expected, atol=1e-4 * np.abs(X_expected).max())
        checked += len(rows)
    assert checked > 500
    assert meta["applied_transform"] == np.eye(4)[:3].tolist()
    # the initialisation cloud: Open3D (what nerfstudio's _load_3D_points uses) reads points and colours
    pc = o3d.io.read_point_cloud(str(out / meta["ply_file_path"]))
    assert len(pc.points) == 5000 and pc.has_colors()
    P = np.asarray(pc.points)
    mesh = o3d.io.read_triangle_mesh(str(work / "mesh.ply"))
    V = np.asarray(mesh.vertices)
    assert (P >= V.min(0) - 1e-5).all() and (P <= V.max(0) + 1e-5).all()
    # the points lie on the surface the depth maps see: most project onto their own depth in some view
    fr = meta["frames"][0]
    c2w = np.array(fr["transform_matrix"])
    w2c_gl = np.linalg.inv(c2w)
    Xc = P @ w2c_gl[:3, :3].T + w2c_gl[:3, 3]
    z = -Xc[:, 2]
    front = z > 0
    u = meta["fl_x"] * Xc[front, 0] / z[front] + meta["cx"]
    v = -meta["fl_y"] * Xc[front, 1] / z[front] + meta["cy"]
    ok = (u >= 0) & (u < meta["w"]) & (v >= 0) & (v < meta["h"])
    dm = np.load(out / fr["depth_file_path"])[v[ok].astype(int), u[ok].astype(int)]
    agree = (dm > 0) & (np.abs(dm - z[front][ok]) < 0.02 * z[front][ok])
    assert agree.sum() > 0.3 * ok.sum() > 0


def test_nerfstudio_per_frame_intrinsics_when_cameras_differ(work, tmp_path):
    import pycolmap

    w = _copy(work, tmp_path / "w")
    rec = pycolmap.Reconstruction(str(w / "sfm" / "model"))
    im = sorted(rec.images.values(), key=lambda i: i.name)[0]
    old = rec.cameras[im.camera_id]
    cam = pycolmap.Camera(model="PINHOLE", width=old.width, height=old.height,
                          params=[old.params[0] * 1.1, old.params[-3] * 1.1, old.params[-2] - 3, old.params[-1] + 2],
                          camera_id=99)
    rec.add_camera_with_trivial_rig(cam)
    pose = im.cam_from_world()
    rec2 = pycolmap.Reconstruction()
    for c in rec.cameras.values():
        rec2.add_camera_with_trivial_rig(c)
    for i in sorted(rec.images.values(), key=lambda i: i.image_id):
        img = pycolmap.Image(name=i.name, camera_id=99 if i.image_id == im.image_id else i.camera_id, image_id=i.image_id)
        rec2.add_image_with_trivial_frame(img, i.cam_from_world())
    shutil.rmtree(w / "sfm" / "model")
    (w / "sfm" / "model").mkdir()
    rec2.write_binary(str(w / "sfm" / "model"))
    out = tmp_path / "ns"
    p = _cli(w, "--format", "nerfstudio", "--out", out, "--num-points", 100)
    assert p.returncode == 0, p.stderr
    meta = json.loads((out / "transforms.json").read_text())
    assert "fl_x" not in meta and "w" not in meta
    fr = next(f for f in meta["frames"] if f["file_path"] == f"images/{im.name}")
    assert (fr["fl_x"], fr["fl_y"], fr["cx"], fr["cy"]) == pytest.approx(tuple(cam.params))
    assert (fr["w"], fr["h"]) == (old.width, old.height)
    c2w = np.array(fr["transform_matrix"])
    center = np.asarray(pose.inverse().translation)
    np.testing.assert_allclose(c2w[:3, 3], center, atol=1e-9)


# ------------------------------------------------------------------------------------------ COLMAP
def test_colmap_model_read_back_by_pycolmap(work, tmp_path):
    import pycolmap

    out = tmp_path / "colmap"
    p = _cli(work, "--format", "colmap", "--out", out, "--num-points", 4000)
    assert p.returncode == 0, p.stderr
    model = out / "sparse" / "0"
    rec = pycolmap.Reconstruction(str(model))  # the layout gsplat's Parser(data_dir) reads: sparse/0 + images/
    src = _sfm(work)
    assert rec.num_reg_images() == src.num_reg_images() == 6 and rec.num_points3D() == 4000
    src_by = {im.name: im for im in src.images.values()}
    for im in rec.images.values():
        s = src_by[im.name]
        assert (out / "images" / im.name).is_file()
        np.testing.assert_allclose(np.asarray(im.cam_from_world().matrix()), np.asarray(s.cam_from_world().matrix()),
                                   atol=1e-9)
        np.testing.assert_allclose(rec.cameras[im.camera_id].calibration_matrix(),
                                   src.cameras[s.camera_id].calibration_matrix(), atol=1e-9)
        assert rec.cameras[im.camera_id].model.name == "PINHOLE"
        d = np.load(out / "depths" / f"{Path(im.name).with_suffix('').as_posix()}.npy")
        np.testing.assert_array_equal(d, np.load(work / "depth" / f"{im.name}.npy"))
    # tracks: every observation projects onto its 2D point and agrees with that view's depth map
    obs = 0
    for pid, pt in rec.points3D.items():
        for el in pt.track.elements:
            im = rec.images[el.image_id]
            cam = rec.cameras[im.camera_id]
            Xc = np.asarray(im.cam_from_world() * pt.xyz)
            uv = np.asarray(cam.img_from_cam(Xc))
            np.testing.assert_allclose(uv, np.asarray(im.points2D[el.point2D_idx].xy), atol=1e-6)
            obs += 1
    assert obs > 4000  # most points are seen by more than one view
    sc = json.loads((out / "depths" / "depth_scale.json").read_text())
    f = sorted((out / "depths").glob("*.npy"))[0]
    png = __import__("cv2").imread(str(f.with_suffix(".png")), -1)
    npy = np.load(f)
    assert png.dtype == np.uint16
    np.testing.assert_allclose(png * sc["scale"], npy, atol=sc["scale"] / 2 + 1e-7)


# ------------------------------------------------------------------------------------------ depth + metric frame
def test_depth_export_and_metric_frame(work, tmp_path):
    import cv2
    import pycolmap
    from scipy.spatial.transform import Rotation

    w = _copy(work, tmp_path / "w")
    out = tmp_path / "d"
    p = _cli(w, "--format", "depth", "--out", out)
    assert p.returncode == 0, p.stderr
    # known poses: the GT alignment is the identity, so metres (x 1 m per GT unit) == SfM units
    for f in sorted((out / "sfm").glob("*.npy")):
        ref = np.load(w / "depth" / f"{f.stem}.png.npy")
        np.testing.assert_array_equal(np.load(f), ref)
        np.testing.assert_allclose(np.load(out / "metres" / f.name), ref, rtol=1e-6)
        for sub in ("sfm", "metres"):
            sc = json.loads((out / sub / "depth_scale.json").read_text())["scale"]
            q = cv2.imread(str(out / sub / f"{f.stem}.png"), cv2.IMREAD_UNCHANGED)
            assert q.dtype == np.uint16
            np.testing.assert_allclose(q * sc, ref, atol=sc / 2 + 1e-6)
    assert json.loads((out / "metres" / "depth_scale.json").read_text())["scale"] == 0.001  # millimetres
    # a scene in another frame: the GT similarity x_gt = s R x + t, GT in millimetres
    s, R, t = 2.5, Rotation.from_euler("xyz", [20, -35, 70], degrees=True).as_matrix(), np.array([0.3, -1.0, 4.0])
    m = json.loads((w / "metrics.json").read_text())
    m["alignment"] = {"scale": s, "R": R.tolist(), "t": t.tolist(), "source": "test"}
    (w / "metrics.json").write_text(json.dumps(m))
    p = _cli(w, "--format", "depth", "--out", out, "--gt-unit-m", 0.001)
    assert p.returncode == 0, p.stderr
    f = sorted((out / "sfm").glob("*.npy"))[0]
    np.testing.assert_allclose(np.load(out / "metres" / f.name), np.load(f) * s * 0.001, rtol=1e-6)
    # COLMAP in the metric frame: camera centres move with the similarity, pixels of the points stay put
    p = _cli(w, "--format", "colmap", "--out", tmp_path / "cm", "--frame", "metric", "--gt-unit-m", 0.001,
             "--num-points", 500, "--images", "none")
    assert p.returncode == 0, p.stderr
    rec, src = pycolmap.Reconstruction(str(tmp_path / "cm" / "sparse" / "0")), _sfm(w)
    sb = {im.name: im for im in src.images.values()}
    for im in rec.images.values():
        c_src = np.asarray(sb[im.name].projection_center())
        np.testing.assert_allclose(np.asarray(im.projection_center()), 0.001 * (s * R @ c_src + t), atol=1e-9)
        X = np.array([[0.1, 0.2, 0.3], [-0.2, 0.05, 0.4]])
        uv_src = [src.cameras[sb[im.name].camera_id].img_from_cam(np.asarray(sb[im.name].cam_from_world() * x))
                  for x in X]
        Xm = 0.001 * (s * X @ R.T + t)
        uv = [rec.cameras[im.camera_id].img_from_cam(np.asarray(im.cam_from_world() * x)) for x in Xm]
        np.testing.assert_allclose(np.array(uv), np.array(uv_src), atol=1e-6)
    assert not (tmp_path / "cm" / "images").exists()


def test_errors_are_one_line_and_exports_atomic(work, tmp_path, monkeypatch):
    import murre.export as ex

    w = _copy(work, tmp_path / "w")
    (w / "metrics.json").unlink()
    p = _cli_process(w, "--format", "nerfstudio", "--frame", "metric")
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "metrics.json" in p.stderr, p.stderr
    p = _cli(tmp_path / "nowhere", "--format", "depth")
    assert p.returncode == 2 and "does not exist" in p.stderr
    out = tmp_path / "d"
    ex.export(w, "depth", out, log=lambda s: None)
    before = sorted(q.name for q in (out / "sfm").iterdir())
    assert not (out / "metres").exists()  # no GT alignment, no metric_scale: SfM units only

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(ex, "_write_png16", boom)
    with pytest.raises(KeyboardInterrupt):
        ex.export(w, "depth", out, ex.ExportOptions(metric_scale=2.0), log=lambda s: None)
    assert sorted(q.name for q in (out / "sfm").iterdir()) == before and not (out / "metres").exists()
    assert not [q for q in tmp_path.iterdir() if q.name.startswith((".tmp_", ".old_"))]
