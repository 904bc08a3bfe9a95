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


def _read_ns_depth(path):
    """A depth file as nerfstudio's data_utils.get_depth_image_from_path reads it, before its scale factor:
    np.load for .npy, else cv2.imread(IMREAD_ANYDEPTH)."""
    import cv2

    if path.suffix == ".npy":
        return np.load(path).astype(np.float32)
    return cv2.imread(str(path), cv2.IMREAD_ANYDEPTH).astype(np.float32)


def _valid_pixels(depth, n=200, seed=0):
    rows, cols = np.nonzero(depth > 0)
    sel = np.random.default_rng(seed).choice(len(rows), min(n, len(rows)), replace=False)
    return rows[sel], cols[sel]


# ------------------------------------------------------------------------------------------ nerfstudio
def test_nerfstudio_conventions_from_outside(work, tmp_path):
    import open3d as o3d

    out = tmp_path / "ns"
    p = _cli(work, "format=nerfstudio", f"out={out}", "num_points=5000")
    assert p.returncode == 0, p.stderr
    meta = json.loads((out / "transforms.json").read_text())
    rec = _sfm(work)
    by_name = {im.name: im for im in rec.images.values()}
    assert len(meta["frames"]) == len(by_name)
    assert all(k in meta for k in ("fl_x", "fl_y", "cx", "cy", "w", "h"))  # one camera: shared intrinsics
    scale = 1e-3  # nerfstudio's default NerfstudioDataParserConfig.depth_unit_scale_factor (millimetres)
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
        raw = _read_ns_depth(out / fr["depth_file_path"])
        assert raw.shape == (cam.height, cam.width)
        depth = raw * scale  # what nerfstudio's get_depth_image_from_path gives with its default factor
        np.testing.assert_allclose(depth, np.load(work / "depth" / f"{name}.npy"), atol=0.5e-3 + 1e-6)
        rows, cols = _valid_pixels(depth)
        # expected: pycolmap unprojects each pixel centre (COLMAP: centre of pixel (c, r) at (c + .5, r + .5))
        xy = np.stack([cols + 0.5, rows + 0.5], 1).astype(np.float64)
        n = np.asarray(cam.cam_from_img(xy))
        Xc = np.concatenate([n, np.ones((len(n), 1))], 1) * depth[rows, cols, None]
        X_expected = np.asarray(im.cam_from_world().inverse() * Xc)
        # nerfstudio: ray through the pixel centre, OpenGL camera (+y up, looking down -z), z-depth
        d_gl = np.stack([(cols + 0.5 - meta["cx"]) / meta["fl_x"], -(rows + 0.5 - meta["cy"]) / meta["fl_y"],
                         -np.ones(len(rows))], 1)
        X_ns = (d_gl * depth[rows, cols, None]) @ c2w[:3, :3].T + c2w[:3, 3]
        np.testing.assert_allclose(X_ns, X_expected, atol=1e-3 * np.abs(X_expected).max())  # millimetre PNGs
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
    dm = (_read_ns_depth(out / fr["depth_file_path"]) * scale)[v[ok].astype(int), u[ok].astype(int)]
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
    (w / "sfm" / "state.json").unlink()  # a model made by hand, not SfM's (load_sfm refuses an edited SfM result)
    out = tmp_path / "ns"
    p = _cli(w, "format=nerfstudio", f"out={out}", "num_points=100")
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
    p = _cli(work, "format=colmap", f"out={out}", "num_points=4000")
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
        d = np.load(out / "zdepth" / f"{Path(im.name).with_suffix('').as_posix()}.npy")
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
    sc = json.loads((out / "zdepth" / "depth_scale.json").read_text())
    f = sorted((out / "zdepth").glob("*.npy"))[0]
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
    p = _cli(w, "format=depth", f"out={out}")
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
    p = _cli(w, "format=depth", f"out={out}", "gt_unit_m=0.001")
    assert p.returncode == 0, p.stderr
    f = sorted((out / "sfm").glob("*.npy"))[0]
    np.testing.assert_allclose(np.load(out / "metres" / f.name), np.load(f) * s * 0.001, rtol=1e-6)
    # COLMAP in the metric frame: camera centres move with the similarity, pixels of the points stay put
    p = _cli(w, "format=colmap", f"out={tmp_path / 'cm'}", "frame=metric", "gt_unit_m=0.001", "num_points=500",
             "images=none")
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
    import murre.export.writing

    w = _copy(work, tmp_path / "w")
    (w / "metrics.json").unlink()
    p = _cli_process(w, "format=nerfstudio", "frame=metric")
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "metrics.json" in p.stderr, p.stderr
    p = _cli(tmp_path / "nowhere", "format=depth")
    assert p.returncode == 2 and "does not exist" in p.stderr
    out = tmp_path / "d"
    ex.export(w, "depth", out, log=lambda s: None)
    before = sorted(q.name for q in (out / "sfm").iterdir())
    assert not (out / "metres").exists()  # no GT alignment, no metric_scale: SfM units only

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(murre.export.writing, "write_png16", boom)
    with pytest.raises(KeyboardInterrupt):
        ex.export(w, "depth", out, ex.ExportOptions(metric_scale=2.0), log=lambda s: None)
    assert sorted(q.name for q in (out / "sfm").iterdir()) == before and not (out / "metres").exists()
    assert not [q for q in tmp_path.iterdir() if q.name.startswith((".tmp_", ".old_"))]


# ------------------------------------------------------------------------------------------ the tools' defaults
def _nerfstudio():
    """nerfstudio's dataparser and depth dataset, or a skip naming the install (it installs without its heavy
    dependencies: ``pip install --no-deps nerfstudio==1.1.5 jaxtyping viser msgspec websockets zstandard``,
    which scripts/setup_env.sh does)."""
    try:
        from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig
        from nerfstudio.data.datasets.depth_dataset import DepthDataset
    except ImportError as e:
        pytest.skip(f"nerfstudio's dataparser is not importable ({e}); scripts/setup_env.sh installs it with --no-deps")
    return NerfstudioDataParserConfig, DepthDataset


def _ns_depth_errors(out, work):
    """Relative differences between a *default* nerfstudio parse of the export (its dataparser, then its
    DepthDataset with the default depth_unit_scale_factor) and murre's depth map x nerfstudio's pose scale,
    at the pixels of every view's SfM points."""
    Config, DepthDataset = _nerfstudio()
    outputs = Config(data=out).setup().get_dataparser_outputs("train")
    assert outputs.metadata["depth_unit_scale_factor"] == 1e-3  # nerfstudio's default, not ours
    ds = DepthDataset(outputs)
    by_name = {im.name: im for im in _sfm(work).images.values()}
    errs = []
    for i, f in enumerate(outputs.image_filenames):
        ns = ds.get_metadata({"image_idx": i})["depth_image"][..., 0].numpy()
        name = Path(f).relative_to(out / "images").as_posix()
        uv = np.array([p.xy for p in by_name[name].points2D if p.has_point3D()])
        c, r = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        ours = np.load(work / "depth" / f"{name}.npy")[r, c] * outputs.dataparser_scale
        ok = ours > 0
        errs.append(np.abs(ns[r, c][ok] - ours[ok]) / ours[ok])
    return np.concatenate(errs), len(outputs.image_filenames)


def test_nerfstudio_default_parse_gives_murre_depth_and_survives_a_copy(work, tmp_path):
    out = tmp_path / "ns"
    p = _cli(work, "format=nerfstudio", f"out={out}", "num_points=2000")
    assert p.returncode == 0, p.stderr
    err, n = _ns_depth_errors(out, work)
    assert n == 6 and len(err) > 300 and err.max() < 0.01, (err.max(), len(err))
    # copied alone to another place (what a cluster job gets): images are files, not links into the work folder
    moved = tmp_path / "elsewhere" / "scene_export"
    shutil.copytree(out, moved, symlinks=True)
    shutil.rmtree(out)
    assert not any(p.is_symlink() for p in moved.rglob("*"))
    err2, _ = _ns_depth_errors(moved, work)
    np.testing.assert_array_equal(err2, err)


def test_image_modes(work, tmp_path):
    import os

    w = _copy(work, tmp_path / "a" / "w")
    for mode in ("relative", "link"):
        out = w / "export" / mode
        p = _cli(w, "format=colmap", f"out={out}", f"images={mode}", "num_points=200", "gs_depth=false")
        assert p.returncode == 0, p.stderr
        links = sorted((out / "images").iterdir())
        assert links and all(q.is_symlink() and q.is_file() for q in links)
        assert all(os.path.isabs(os.readlink(q)) == (mode == "link") for q in links)
    # relative links keep working when the whole scene folder moves; absolute ones still point at the old place
    moved = tmp_path / "b"
    shutil.move(tmp_path / "a", moved)
    w2 = moved / w.relative_to(tmp_path / "a")
    assert all(q.is_file() for q in (w2 / "export" / "relative" / "images").iterdir())
    assert not any(q.is_file() for q in (w2 / "export" / "link" / "images").iterdir())


def test_export_is_readable_by_other_users(work, tmp_path):
    import os
    import stat
    import tempfile

    old = os.umask(0o022)
    try:
        share = Path(tempfile.mkdtemp(prefix="murre_share_", dir=tempfile.gettempdir()))  # 0700: opened below
        try:
            os.chmod(share, 0o755)
            out = share / "ns"
            p = _cli(work, "format=nerfstudio", f"out={out}", "num_points=200")
            assert p.returncode == 0, p.stderr
            for q in [out, *out.rglob("*")]:
                m = stat.S_IMODE(q.stat().st_mode)
                assert m & 0o055 == 0o055 if q.is_dir() else m & 0o044 == 0o044, (q, oct(m))
            assert stat.S_IMODE(out.stat().st_mode) == 0o755  # the umask's mode, not mkdtemp's 0700
            if os.geteuid() == 0 and shutil.which("su"):
                r = subprocess.run(["su", "nobody", "-s", "/bin/sh", "-c",
                                    f"cd '{out}' && find . -type f -exec cat {{}} + | wc -c"],
                                   capture_output=True, text=True, timeout=60)
                size = sum(q.stat().st_size for q in out.rglob("*") if q.is_file())
                assert r.returncode == 0 and int(r.stdout.strip()) == size, r.stderr
        finally:
            shutil.rmtree(share, ignore_errors=True)
        # a private umask stays private
        os.umask(0o077)
        out = tmp_path / "private"
        assert _cli(work, "format=depth", f"out={out}").returncode == 0
        assert stat.S_IMODE(out.stat().st_mode) == 0o700
    finally:
        os.umask(old)


def _3dgs_inverse_depth(out):
    """The original 3DGS's depth inputs for ``train.py -s OUT -d depths``, re-implemented from its source
    (graphdeco-inria/gaussian-splatting): scene/dataset_readers.py readColmapSceneInfo reads
    sparse/0/depth_params.json (exits when it is missing) and gives every entry the median of the scales > 0;
    readColmapCameras keys each image by its name without the extension (name[:-n_remove]) and reads
    <depths>/<that>.png; utils/camera_utils.py loadCam divides the PNG by 2**16; scene/cameras.py Camera marks
    the map unreliable (mask 0) when its scale is outside [0.2, 5] x the median and otherwise uses
    invdepth * scale + offset.  Returns {image name: (inverse depth map, reliable)}."""
    import cv2
    import pycolmap

    params = json.loads((out / "sparse" / "0" / "depth_params.json").read_text())
    scales = np.array([params[k]["scale"] for k in params])
    med = np.median(scales[scales > 0]) if (scales > 0).sum() else 0
    res = {}
    for im in pycolmap.Reconstruction(str(out / "sparse" / "0")).images.values():
        key = im.name[:-(len(im.name.split(".")[-1]) + 1)]
        inv = cv2.imread(str(out / "depths" / f"{key}.png"), -1).astype(np.float32) / float(2 ** 16)
        p = params[key]
        reliable = not (p["scale"] < 0.2 * med or p["scale"] > 5 * med)
        if p["scale"] > 0:
            inv = inv * p["scale"] + p["offset"]
        res[im.name] = (inv, reliable)
    return res


def test_3dgs_depth_option_loads_in_3dgs_convention(work, tmp_path):
    out = tmp_path / "gs"
    p = _cli(work, "format=colmap", f"out={out}", "num_points=3000")
    assert p.returncode == 0, p.stderr
    got = _3dgs_inverse_depth(out)
    assert len(got) == 6
    rel = []
    for name, (inv, reliable) in got.items():
        assert reliable
        d = np.load(work / "depth" / f"{name}.npy")
        ok = d > 0
        rel.append(np.abs(inv[ok] * d[ok] - 1.0))  # |inverse depth x depth - 1|: the relative error
    rel = np.concatenate(rel)
    assert np.median(rel) < 0.01 and np.percentile(rel, 95) < 0.03, (np.median(rel), np.percentile(rel, 95))
    # gs_depth=false: no 3DGS folder, and 3DGS's loader would stop (no depth_params.json) only if asked for depth
    out2 = tmp_path / "nogs"
    assert _cli(work, "format=colmap", f"out={out2}", "num_points=300", "gs_depth=false").returncode == 0
    assert not (out2 / "depths").exists() and not (out2 / "sparse" / "0" / "depth_params.json").exists()
    assert (out2 / "zdepth").is_dir()


def test_depth_export_carries_cameras(work, tmp_path):
    """cameras.json alone back-projects the maps onto the points pycolmap unprojects from the SfM model."""
    out = tmp_path / "d"
    assert _cli(work, "format=depth", f"out={out}").returncode == 0
    cams = json.loads((out / "sfm" / "cameras.json").read_text())
    assert "undistorted" in cams["image_size"]
    rec = _sfm(work)
    by = {im.name: im for im in rec.images.values()}
    for v in cams["views"]:
        d = np.load(out / "sfm" / f"{v['file']}.npy")
        assert d.shape == (v["height"], v["width"])
        rows, cols = _valid_pixels(d, 50)
        K, T = np.array(v["K"]), np.array(v["cam_from_world"])
        pix = np.stack([cols + 0.5, rows + 0.5, np.ones(len(rows))], 1)
        Xc = (pix @ np.linalg.inv(K).T) * d[rows, cols, None]
        X = (Xc - T[:, 3]) @ T[:, :3]  # R^T (x - t)
        im = by[v["name"]]
        n = np.asarray(rec.cameras[im.camera_id].cam_from_img(pix[:, :2]))
        X_ref = np.asarray(im.cam_from_world().inverse() * (np.concatenate([n, np.ones((len(n), 1))], 1) * d[rows, cols, None]))
        np.testing.assert_allclose(X, X_ref, atol=1e-6)
    man = json.loads((out / "murre_export.json").read_text())
    assert man["image_size"] == ["224x168"] and "undistorted" in man["image_size_note"]


# ------------------------------------------------------------------------------------------ issue 25: never delete
def _api(work, fmt, out=None, **options):
    """``murre.export.export`` -> (True, "") or (False, the one-line message of its UsageError)."""
    from murre.core.errors import UsageError
    from murre.export import ExportOptions, export

    try:
        export(work, fmt, out, ExportOptions(**options), log=lambda s: None)
    except UsageError as e:
        assert "\n" not in str(e)
        return False, str(e)
    return True, ""


def test_out_never_replaces_what_the_export_did_not_write(work, tmp_path):
    w = _copy(work, tmp_path / "w")
    scene = w.parent
    precious = tmp_path / "dir" / "precious" / "thesis.tex"
    precious.parent.mkdir(parents=True)
    precious.write_text("years of work")
    before = sorted(p.relative_to(scene).as_posix() for p in scene.rglob("*"))
    for out, words in ((tmp_path / "dir", "murre_export.json"), (scene, "input folder"), (w, "input folder"),
                       (scene / "images", "input folder"), (scene / "images" / "x", "image folder"),
                       (w / "depth" / "x", "depth/"), (tmp_path, "input folder")):
        ok, msg = _api(w, "nerfstudio", out, num_points=100)
        assert not ok and words in msg, (out, msg)
    assert precious.read_text() == "years of work"
    assert sorted(p.relative_to(scene).as_posix() for p in scene.rglob("*")) == before
    p = _cli_process(w, "format=nerfstudio", f"out={tmp_path / 'dir'}")  # the command line: one line, exit 2
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "murre_export.json" in p.stderr, p.stderr
    # an empty folder, then the export's own earlier export, are replaced
    empty = tmp_path / "empty"
    empty.mkdir()
    assert _api(w, "depth", empty) == (True, "")
    assert _api(w, "depth", empty) == (True, "")
    assert (empty / "sfm").is_dir()
    # ... but not once someone put a file of theirs into it
    (empty / "sfm" / "notes.txt").write_text("mine")
    ok, msg = _api(w, "depth", empty)
    assert not ok and "notes.txt" in msg
    assert (empty / "sfm" / "notes.txt").read_text() == "mine"
    assert not [q for q in tmp_path.iterdir() if q.name.startswith((".tmp_", ".old_"))]


def test_infinite_units_are_refused(work, tmp_path):
    for key, value in (("gt_unit_m", float("inf")), ("metric_scale", float("inf")), ("metric_scale", float("nan")),
                       ("gt_unit_m", -1.0)):
        ok, msg = _api(work, "depth", tmp_path / "d", **{key: value})
        assert not ok and key in msg and "finite" in msg, (key, value, msg)
        assert not (tmp_path / "d").exists()
    p = _cli_process(work, "format=depth", f"out={tmp_path / 'd'}", "metric_scale=inf")
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "metric_scale" in p.stderr, p.stderr


def test_damaged_inputs_are_refused(work, tmp_path):
    w = _copy(work, tmp_path / "w")
    # a truncated mesh.ply is not silently replaced by points.ply
    mesh = w / "mesh.ply"
    data = mesh.read_bytes()
    mesh.write_bytes(data[: len(data) // 2])
    ok, msg = _api(w, "nerfstudio", tmp_path / "ns", num_points=100)
    assert not ok and "mesh.ply" in msg and "truncated" in msg, msg
    # the same size, one byte changed: not the file fusion wrote (run.json's record)
    mesh.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    ok, msg = _api(w, "nerfstudio", tmp_path / "ns", num_points=100)
    assert not ok and "not the file the fusion stage wrote" in msg, msg
    assert _api(w, "nerfstudio", tmp_path / "ns", num_points=100, points="sfm") == (True, "")
    # a depth map edited x10 is refused, naming it
    f = sorted((w / "depth").glob("*.png.npy"))[0]
    np.save(f, np.load(f) * 10)
    ok, msg = _api(w, "depth", tmp_path / "d")
    assert not ok and f.name in msg and "not the depth map the depth stage wrote" in msg, msg
    assert not (tmp_path / "d").exists()


def test_bad_numbers_are_refused(work, tmp_path):
    for options, words in (({"num_points": 10 ** 12}, "memory"), ({"track_tolerance": -1.0}, "track_tolerance"),
                           ({"track_tolerance": 2.0}, "track_tolerance"), ({"num_points": 0}, "num_points"),
                           ({"images": "symlink"}, "images")):
        ok, msg = _api(work, "colmap", tmp_path / "c", **options)
        assert not ok and words in msg, (options, msg)
    for arg, words in (("num_points=1e6", "integer"), ("colour=red", "unknown option")):
        p = _cli(work, "format=colmap", f"out={tmp_path / 'c'}", arg)
        assert p.returncode == 2 and p.stderr.count("\n") == 1 and words in p.stderr, (arg, p.stderr)


def test_unwritable_output_is_one_line_and_leaves_nothing(work, tmp_path, monkeypatch):
    import errno
    import os
    import tempfile

    w = _copy(work, tmp_path / "w")
    real, save = tempfile.mkdtemp, np.save

    def ro(*a, **k):  # a read-only work folder (root ignores mode bits, so the file system's answer is faked)
        raise OSError(errno.EROFS, "Read-only file system", k.get("dir"))

    monkeypatch.setattr(tempfile, "mkdtemp", ro)
    ok, msg = _api(w, "depth")
    assert not ok and "Read-only file system" in msg and str(w / "export" / "depth") in msg, msg
    monkeypatch.setattr(tempfile, "mkdtemp", real)
    assert not (w / "export").exists() or not list((w / "export").iterdir())
    # the disk fills half-way: one line, no .tmp_ left, the earlier export kept
    assert _api(w, "depth") == (True, "")
    listing = lambda: sorted(q.relative_to(w).as_posix() for q in (w / "export").rglob("*"))  # noqa: E731
    before = listing()

    def full(path, arr, *a, **k):
        if "metres" in str(path):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return save(path, arr, *a, **k)

    monkeypatch.setattr(np, "save", full)
    ok, msg = _api(w, "depth", metric_scale=2.0)
    assert not ok and "No space left on device" in msg, msg
    assert listing() == before  # the earlier export as it was, no .tmp_ / .old_ folder left
    monkeypatch.setattr(np, "save", save)
    if os.geteuid() != 0:  # the real thing where mode bits bind
        os.chmod(w / "export", 0o555)
        try:
            p = _cli(w, "format=colmap", "num_points=100")
            assert p.returncode == 2 and p.stderr.count("\n") == 1
        finally:
            os.chmod(w / "export", 0o755)


def test_command_line_convention(work, tmp_path):
    out = tmp_path / "c"
    p = _cli_process(work, "--format", "depth", "--out", out)  # murre 0.1's flags: still work, with a notice
    assert p.returncode == 0 and "deprecated" in p.stderr and "format=..." in p.stderr, p.stderr
    p = _cli_process(work, "format=depth", f"out={out}")
    assert p.returncode == 0 and "deprecated" not in p.stderr, p.stderr
    p = _cli_process(work)
    assert p.returncode == 2 and "format=" in p.stderr
    p = _cli_process("-h")
    assert p.returncode == 0 and "key=value" in p.stdout


def test_read_only_work_folder_and_out_for_real(work, tmp_path):
    """The same on a real read-only bind mount (root and mount namespaces, as tests/test_reliability.py)."""
    from tests.test_reliability import NAMESPACES, _ns_run, _ro_bind

    if not NAMESPACES:
        pytest.skip("needs root and mount namespaces (unshare -m) for read-only bind mounts")
    w = _copy(work, tmp_path / "w")
    shutil.rmtree(w / "export", ignore_errors=True)
    before = sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*"))
    r = _ns_run(_ro_bind(w.parent), [sys.executable, REPO / "scripts" / "export.py", w, "format=depth"])
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Read-only file system" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and str(w / "export" / "depth") in r.stderr
    ro = tmp_path / "ro"
    ro.mkdir()
    before.append("ro")
    r = _ns_run(_ro_bind(ro), [sys.executable, REPO / "scripts" / "export.py", w, "format=colmap", f"out={ro / 'c'}",
                               "num_points=100"])
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Read-only file system" in r.stderr, r.stderr
    assert sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*")) == sorted(before)
