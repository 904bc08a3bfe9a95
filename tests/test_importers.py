"""Known-camera importers: synthetic fixtures in each source format, checked by reprojection through the
written COLMAP model, plus the real datasets in ../shared/data when present."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from murre.scene import SceneError, invert_pose, load_scene, write_known_model
from murre.scene.importers import (
    decompose_projection,
    import_7scenes,
    import_cameras,
    import_log,
    import_middlebury,
    import_monosdf,
    import_neus,
    import_scene,
    read_log_trajectory,
)
from tests.conftest import REPO, shared_dataset

W, H = 80, 60


# ----------------------------------------------------------------------------------------------------
# helpers


def random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def random_K(rng) -> np.ndarray:
    """Source-convention K (integer pixel centres), fx != fy, principal point off-centre, no skew."""
    return np.array([[rng.uniform(60, 90), 0.0, rng.uniform(28, 36)],
                     [0.0, rng.uniform(40, 55), rng.uniform(33, 38)],
                     [0.0, 0.0, 1.0]])


def random_w2c(rng, target: np.ndarray, dist: float = 3.0) -> np.ndarray:
    """World-to-camera 3x4 with a random rotation, looking at ``target`` from ``dist``."""
    R = random_rotation(rng)
    t = np.array([0.0, 0.0, dist]) - R @ target
    return np.concatenate([R, t[:, None]], axis=1)


def project_source(K: np.ndarray, w2c: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Integer-centre pixels of world points X (N,3) through K [R | t]."""
    x = (K @ (X @ w2c[:, :3].T + w2c[:, 3]).T).T
    return x[:, :2] / x[:, 2:]


def colmap_pixels(model_dir: Path, X: np.ndarray) -> dict[str, np.ndarray]:
    rec = pycolmap.Reconstruction(str(model_dir))
    out = {}
    for img in rec.images.values():
        M = np.asarray(img.cam_from_world().matrix())
        Xc = X @ M[:, :3].T + M[:, 3]
        out[img.name] = np.asarray(rec.cameras[img.camera_id].img_from_cam(Xc))
    return out


def check_model(model_dir: Path, X_model: np.ndarray, expected_source_px: dict[str, np.ndarray],
                shift=None):
    """COLMAP-model pixels of X_model == source pixels + 0.5 (or ``shift(px)``) for every image."""
    got = colmap_pixels(model_dir, X_model)
    assert sorted(got) == sorted(expected_source_px)
    for name, px in expected_source_px.items():
        want = px + 0.5 if shift is None else shift(px)
        np.testing.assert_allclose(got[name], want, atol=1e-6, rtol=0, err_msg=name)


def write_images(folder: Path, names, size=(W, H)):
    folder.mkdir(parents=True, exist_ok=True)
    for n in names:
        img = np.zeros((size[1], size[0], 3), np.uint8)
        img[:, :, 1] = 128
        assert cv2.imwrite(str(folder / n), img)


def fmt(M) -> str:
    return "\n".join(" ".join(f"{v:.17g}" for v in row) for row in np.atleast_2d(M)) + "\n"


def points(rng, center, n=6, spread=0.3):
    return center + rng.uniform(-spread, spread, size=(n, 3))


def one_line_error(excinfo, *needles):
    msg = str(excinfo.value)
    assert "\n" not in msg
    for nd in needles:
        assert nd in msg, msg


# ----------------------------------------------------------------------------------------------------
# MonoSDF / IDR / NeuS


def make_npz(tmp_path: Path, rng, n: int, with_scale: bool, name="cameras.npz", neg_scale_cam=1):
    """An IDR-style npz. Returns (path, list of (K, w2c in original world)), scale_mats)."""
    cams, arrays, scales = [], {}, []
    center_n = np.array([0.1, -0.2, 0.05])
    for i in range(n):
        S = np.eye(4)
        if with_scale:
            S[:3, :3] *= 2.7
            S[:3, 3] = [10.0, -4.0, 30.0]
        scales.append(S)
        center_w = S[:3, :3] @ center_n + S[:3, 3]
        K = random_K(rng)
        w2c = random_w2c(rng, center_w, dist=3.0 * (2.7 if with_scale else 1.0))
        P = np.eye(4)
        P[:3] = K @ w2c
        if i == neg_scale_cam:  # projective scale is arbitrary, even its sign
            P[:3] *= -2.5
        arrays[f"world_mat_{i}"] = P
        if with_scale:
            arrays[f"scale_mat_{i}"] = S
        arrays[f"camera_mat_{i}"] = np.eye(4)  # NeuS/IDR extras are ignored
        cams.append((K, w2c))
    path = tmp_path / name
    np.savez(path, **arrays)
    return path, cams, scales, center_n


@pytest.mark.parametrize("with_scale,normalize", [(True, True), (True, False), (False, True)])
def test_monosdf_npz(tmp_path, with_scale, normalize):
    rng = np.random.default_rng(1)
    n = 12  # > 10: world_mat_10 must not sort before world_mat_2
    path, cams, scales, center_n = make_npz(tmp_path, rng, n, with_scale)
    names = [f"{i:06d}_rgb.png" for i in range(n)]
    write_images(tmp_path, names)
    write_images(tmp_path, [f"{i:06d}_normal.png" for i in range(n)])  # MonoSDF extras: not images of cams
    views = import_monosdf(path, normalize=normalize)
    assert [v.name for v in views] == names
    assert all((v.width, v.height) == (W, H) for v in views)
    for v, (K, _) in zip(views, cams):
        np.testing.assert_allclose(v.K[:2, 2], K[:2, 2] + 0.5, atol=1e-9)
        np.testing.assert_allclose(np.diag(v.K)[:2], np.diag(K)[:2], rtol=1e-12)
        assert np.linalg.det(v.cam_from_world[:, :3]) == pytest.approx(1.0)
    model = write_known_model(tmp_path / "scene", views)

    X_n = points(rng, center_n)
    X_w = X_n @ scales[0][:3, :3].T + scales[0][:3, 3]
    X_model = X_n if (with_scale and normalize) else X_w
    check_model(model, X_model, {nm: project_source(K, w2c, X_w) for nm, (K, w2c) in zip(names, cams)})


def test_monosdf_source_size_crop_resize(tmp_path):
    """world_mats for 160x120, images 48x48: centred crop to 120x120 then resize (like DTU in MonoSDF)."""
    rng = np.random.default_rng(2)
    arrays, cams = {}, []
    for i in range(3):
        K = np.array([[150.0, 0, 81.3], [0, 140.0, 57.9], [0, 0, 1]])
        w2c = random_w2c(rng, np.zeros(3))
        arrays[f"world_mat_{i}"] = np.vstack([K @ w2c, [0, 0, 0, 1]])
        cams.append((K, w2c))
    np.savez(tmp_path / "cameras.npz", **arrays)
    names = [f"{i:06d}_rgb.png" for i in range(3)]
    write_images(tmp_path, names, size=(48, 48))
    with pytest.raises(SceneError) as ei:
        import_monosdf(tmp_path / "cameras.npz")
    one_line_error(ei, "cameras.npz", "outside", "source")
    views = import_monosdf(tmp_path / "cameras.npz", source_size=(160, 120))
    model = write_known_model(tmp_path / "scene", views)
    X = points(rng, np.zeros(3))
    s, ox = 48 / 120, 20.0
    check_model(model, X, {n: project_source(K, w2c, X) for n, (K, w2c) in zip(names, cams)},
                shift=lambda px: (px + 0.5 - [ox, 0.0]) * s)


def test_neus_npz_and_dispatcher(tmp_path):
    rng = np.random.default_rng(3)
    path, cams, scales, center_n = make_npz(tmp_path, rng, 3, True, name="cameras_sphere.npz")
    names = [f"{i:03d}.png" for i in range(3)]
    write_images(tmp_path / "image", names)
    write_images(tmp_path / "mask", names)
    views = import_cameras("neus", tmp_path)  # folder input: cameras_sphere.npz, images in image/
    assert [v.name for v in views] == names
    assert [v.name for v in import_neus(path)] == names
    model = write_known_model(tmp_path / "scene", views, text=True)
    assert (model / "cameras.txt").is_file()
    X_n = points(rng, center_n)
    X_w = X_n * 2.7 + scales[0][:3, 3]
    check_model(model, X_n, {nm: project_source(K, w2c, X_w) for nm, (K, w2c) in zip(names, cams)})


def test_npz_explicit_names_and_size(tmp_path):
    rng = np.random.default_rng(4)
    path, cams, _, center_n = make_npz(tmp_path, rng, 2, False)
    views = import_monosdf(path, image_names=["a.jpg", "b.jpg"], image_size=(W, H))
    assert [v.name for v in views] == ["a.jpg", "b.jpg"]
    with pytest.raises(SceneError) as ei:
        import_monosdf(path, image_names=["a.jpg"], image_size=(W, H))
    one_line_error(ei, "cameras.npz", "2 cameras but 1 images")


def test_decompose_projection_signs():
    rng = np.random.default_rng(5)
    K = random_K(rng)
    w2c = random_w2c(rng, np.ones(3))
    for scale in (1.0, -3.0, 1e-3):
        K2, R2, t2 = decompose_projection(scale * K @ w2c)
        np.testing.assert_allclose(K2, K, rtol=1e-12, atol=1e-10)
        np.testing.assert_allclose(R2, w2c[:, :3], atol=1e-12)
        np.testing.assert_allclose(t2, w2c[:, 3], atol=1e-12)


def test_npz_validation(tmp_path):
    rng = np.random.default_rng(6)
    write_images(tmp_path, ["000000_rgb.png", "000001_rgb.png"])
    with pytest.raises(SceneError) as ei:
        import_monosdf(tmp_path / "nope.npz")
    one_line_error(ei, "nope.npz", "does not exist")

    np.savez(tmp_path / "cameras.npz", world_mat_0=np.eye(3), world_mat_1=np.eye(3))
    with pytest.raises(SceneError) as ei:
        import_monosdf(tmp_path / "cameras.npz")
    one_line_error(ei, "cameras.npz", "world_mat_0", "shape")

    good = np.vstack([random_K(rng) @ random_w2c(rng, np.zeros(3)), [0, 0, 0, 1]])
    bad = good.copy()
    bad[0, 0] = np.nan
    np.savez(tmp_path / "cameras.npz", world_mat_0=good, world_mat_1=bad)
    with pytest.raises(SceneError) as ei:
        import_monosdf(tmp_path / "cameras.npz")
    one_line_error(ei, "cameras.npz", "world_mat_1", "non-finite")

    S = np.diag([1.0, 2.0, 1.0, 1.0])  # non-uniform: not a similarity
    np.savez(tmp_path / "cameras.npz", world_mat_0=good, world_mat_1=good, scale_mat_0=S, scale_mat_1=S)
    with pytest.raises(SceneError) as ei:
        import_monosdf(tmp_path / "cameras.npz")
    one_line_error(ei, "cameras.npz", "scale_mat_0", "similarity")
    assert len(import_monosdf(tmp_path / "cameras.npz", normalize=False)) == 2

    skewK = np.array([[70.0, 5.0, 35.0], [0, 60.0, 30.0], [0, 0, 1]])
    sk = np.vstack([skewK @ random_w2c(rng, np.zeros(3)), [0, 0, 0, 1]])
    np.savez(tmp_path / "cameras.npz", world_mat_0=good, world_mat_1=sk)
    with pytest.raises(SceneError) as ei:
        import_monosdf(tmp_path / "cameras.npz")
    one_line_error(ei, "cameras.npz", "skew")

    np.savez(tmp_path / "cameras.npz", world_mat_0=good, world_mat_2=good)
    with pytest.raises(SceneError) as ei:
        import_monosdf(tmp_path / "cameras.npz")
    one_line_error(ei, "cameras.npz", "indices")


# ----------------------------------------------------------------------------------------------------
# Open3D .log


def write_log(path: Path, c2ws):
    with open(path, "w") as f:
        for i, T in enumerate(c2ws):
            f.write(f"{i}\t{i}\t{i + 1}\n")
            f.write(fmt(T))


def make_log_scene(tmp_path, rng, n=3):
    K = random_K(rng)
    w2cs = [random_w2c(rng, np.zeros(3)) for _ in range(n)]
    c2ws = [np.vstack([invert_pose(w), [0, 0, 0, 1]]) for w in w2cs]
    write_log(tmp_path / "traj.log", c2ws)
    (tmp_path / "intrinsics.txt").write_text(fmt(K))
    names = [f"{1000 + 7 * i:07d}-{i}.jpg" for i in range(n)]
    write_images(tmp_path / "image", names)
    return K, w2cs, names


def test_log(tmp_path):
    rng = np.random.default_rng(7)
    K, w2cs, names = make_log_scene(tmp_path, rng)
    views = import_log(tmp_path / "traj.log", tmp_path / "intrinsics.txt", image_dir=tmp_path / "image")
    assert [v.name for v in views] == names
    assert import_cameras("log", tmp_path / "traj.log")[0].name == names[0]  # defaults: intrinsics.txt, image/
    model = write_known_model(tmp_path / "scene", views)
    X = points(rng, np.zeros(3))
    check_model(model, X, {n: project_source(K, w, X) for n, w in zip(names, w2cs)})
    assert len(pycolmap.Reconstruction(str(model)).cameras) == 1


def test_log_validation(tmp_path):
    rng = np.random.default_rng(8)
    make_log_scene(tmp_path, rng)
    log = tmp_path / "traj.log"
    lines = log.read_text().splitlines()

    log.write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(SceneError) as ei:
        read_log_trajectory(log)
    one_line_error(ei, "traj.log", "blocks of 5")

    bad = list(lines)
    bad[2] = "nan 0 0 0"
    log.write_text("\n".join(bad) + "\n")
    with pytest.raises(SceneError) as ei:
        import_log(log)
    one_line_error(ei, "traj.log", "non-finite")

    bad = list(lines)
    bad[1] = "2 0 0 0"
    log.write_text("\n".join(bad) + "\n")
    with pytest.raises(SceneError) as ei:
        import_log(log)
    one_line_error(ei, "traj.log", "not a rotation")

    log.write_text("\n".join(lines) + "\n")
    with pytest.raises(SceneError) as ei:
        import_log(log, intrinsics=tmp_path / "missing_K.txt")
    one_line_error(ei, "missing_K.txt", "does not exist")

    (tmp_path / "K2.txt").write_text("1 0 0\n0 1 0\n")
    with pytest.raises(SceneError) as ei:
        import_log(log, intrinsics=tmp_path / "K2.txt")
    one_line_error(ei, "K2.txt", "6 numbers")

    write_images(tmp_path / "image", ["zzz_extra.jpg"])
    with pytest.raises(SceneError) as ei:
        import_log(log)
    one_line_error(ei, "traj.log", "3 cameras but 4 images")


# ----------------------------------------------------------------------------------------------------
# 7-Scenes


def make_7scenes(folder: Path, rng, frames=(0, 10, 20), ext=".png"):
    folder.mkdir(parents=True, exist_ok=True)
    K = random_K(rng)
    (folder / "color-intrinsics.txt").write_text(fmt(K))
    w2cs = {}
    for f in frames:
        w2c = random_w2c(rng, np.array([0.5, 0.0, 1.0]))
        (folder / f"frame-{f:06d}.pose.txt").write_text(fmt(np.vstack([invert_pose(w2c), [0, 0, 0, 1]])))
        write_images(folder, [f"frame-{f:06d}.color{ext}"])
        cv2.imwrite(str(folder / f"frame-{f:06d}.depth.png"), np.zeros((H, W), np.uint16))
        w2cs[f"frame-{f:06d}.color{ext}"] = w2c
    return K, w2cs


@pytest.mark.parametrize("ext", [".png", ".jpg"])
def test_7scenes(tmp_path, ext):
    rng = np.random.default_rng(9)
    seq = tmp_path / "seq-01"
    K, w2cs = make_7scenes(seq, rng, ext=ext)
    views = import_7scenes(seq)
    assert [v.name for v in views] == sorted(w2cs)
    model = write_known_model(tmp_path / "scene", views)
    X = points(rng, np.array([0.5, 0.0, 1.0]))
    check_model(model, X, {n: project_source(K, w, X) for n, w in w2cs.items()})


def test_7scenes_validation(tmp_path):
    rng = np.random.default_rng(10)
    seq = tmp_path / "seq"
    make_7scenes(seq, rng)
    pose = seq / "frame-000010.pose.txt"
    T = np.loadtxt(pose)
    T[:3, :3] *= 1.1  # scaled: not rigid
    pose.write_text(fmt(T))
    with pytest.raises(SceneError) as ei:
        import_7scenes(seq)
    one_line_error(ei, "frame-000010.pose.txt", "not a rotation")

    pose.write_text(fmt(T[:3]))
    with pytest.raises(SceneError) as ei:
        import_7scenes(seq)
    one_line_error(ei, "frame-000010.pose.txt", "12 numbers")

    pose.write_text(fmt(np.eye(4)))
    (seq / "frame-000020.color.png").unlink()
    with pytest.raises(SceneError) as ei:
        import_7scenes(seq)
    one_line_error(ei, "frame-000020.color.png", "does not exist")

    (seq / "color-intrinsics.txt").unlink()
    with pytest.raises(SceneError) as ei:
        import_7scenes(seq)
    one_line_error(ei, "color-intrinsics.txt")


# ----------------------------------------------------------------------------------------------------
# Middlebury


def make_middlebury(folder: Path, rng, n=3):
    folder.mkdir(parents=True, exist_ok=True)
    cams = {}
    lines = [str(n)]
    for i in range(n):
        K, w2c = random_K(rng), random_w2c(rng, np.zeros(3), dist=0.6)
        name = f"obj{i + 1:04d}.png"
        lines.append(" ".join([name] + [f"{v:.17g}" for v in np.concatenate([K.ravel(), w2c[:, :3].ravel(),
                                                                            w2c[:, 3]])]))
        cams[name] = (K, w2c)
    write_images(folder, list(cams))
    (folder / "obj_par.txt").write_text("\n".join(lines) + "\n")
    return cams


def test_middlebury(tmp_path):
    rng = np.random.default_rng(11)
    cams = make_middlebury(tmp_path / "mb", rng)
    views = import_middlebury(tmp_path / "mb" / "obj_par.txt")
    assert [v.name for v in views] == list(cams)
    model = write_known_model(tmp_path / "scene", views)
    X = points(rng, np.zeros(3), spread=0.05)
    check_model(model, X, {n: project_source(K, w, X) for n, (K, w) in cams.items()})
    assert len(pycolmap.Reconstruction(str(model)).cameras) == 3  # one K per line


def test_middlebury_validation(tmp_path):
    rng = np.random.default_rng(12)
    make_middlebury(tmp_path, rng)
    par = tmp_path / "obj_par.txt"
    lines = par.read_text().splitlines()
    par.write_text("\n".join(["4"] + lines[1:]) + "\n")
    with pytest.raises(SceneError) as ei:
        import_middlebury(par)
    one_line_error(ei, "obj_par.txt", "header says 4")
    par.write_text("\n".join(lines[:2] + [lines[2].rsplit(" ", 1)[0]] + lines[3:]) + "\n")
    with pytest.raises(SceneError) as ei:
        import_middlebury(par)
    one_line_error(ei, "obj_par.txt", "line 3", "21 fields")
    toks = lines[1].split()
    toks[10:19] = ["1", "0", "0", "0", "1", "0", "0", "0", "-1"]  # reflection
    par.write_text("\n".join([lines[0], " ".join(toks)] + lines[2:]) + "\n")
    with pytest.raises(SceneError) as ei:
        import_middlebury(par)
    one_line_error(ei, "obj_par.txt", "line 2", "reflection")


# ----------------------------------------------------------------------------------------------------
# scene writing and CLI


def run_cli(*args):
    return subprocess.run([sys.executable, str(REPO / "scripts" / "import_scene.py"), *map(str, args)],
                          capture_output=True, text=True, cwd=REPO, timeout=60)


def test_cli_log_link_and_copy(tmp_path):
    rng = np.random.default_rng(13)
    src = tmp_path / "src"
    src.mkdir()
    K, w2cs, names = make_log_scene(src, rng)
    scene = tmp_path / "scene"
    r = run_cli("--format", "log", "--input", src / "traj.log", "--intrinsics", src / "intrinsics.txt",
                "--scene", scene)
    assert r.returncode == 0, r.stderr
    assert len(r.stdout.strip().splitlines()) == 1 and "3 images" in r.stdout
    assert all((scene / "images" / n).is_symlink() for n in names)
    sc = load_scene(scene)
    assert sc.image_names == names and sc.has_known_poses
    X = points(rng, np.zeros(3))
    check_model(sc.known_model_dir, X, {n: project_source(K, w, X) for n, w in zip(names, w2cs)})

    scene2 = tmp_path / "scene2"
    r = run_cli("--format", "log", "--input", src / "traj.log", "--images", src / "image",
                "--scene", scene2, "--copy-images", "--text")
    assert r.returncode == 0, r.stderr
    assert all((scene2 / "images" / n).is_file() and not (scene2 / "images" / n).is_symlink() for n in names)
    assert (scene2 / "sparse" / "0" / "images.txt").is_file()
    r = run_cli("--format", "log", "--input", src / "traj.log", "--scene", scene2, "--copy-images")  # rerun
    assert r.returncode == 0, r.stderr


def test_cli_images_already_in_scene(tmp_path):
    rng = np.random.default_rng(14)
    scene = tmp_path / "scene"
    cams = make_middlebury(scene / "images", rng)
    r = run_cli("--format", "middlebury", "--input", scene / "images" / "obj_par.txt", "--scene", scene)
    assert r.returncode == 0, r.stderr
    assert "0 images linked" in r.stdout
    assert not any(p.is_symlink() for p in (scene / "images").iterdir())
    assert len(pycolmap.Reconstruction(str(scene / "sparse" / "0")).images) == len(cams)


def test_cli_errors(tmp_path):
    r = run_cli("--format", "monosdf", "--input", tmp_path / "missing.npz", "--scene", tmp_path / "s")
    assert r.returncode == 2
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "missing.npz" in err[0]
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "s").exists()


def test_import_scene_monosdf_keep_world(tmp_path):
    rng = np.random.default_rng(15)
    path, cams, scales, center_n = make_npz(tmp_path, rng, 2, True)
    names = ["000000_rgb.png", "000001_rgb.png"]
    write_images(tmp_path, names)
    r = run_cli("--format", "monosdf", "--input", path, "--scene", tmp_path / "s", "--keep-world")
    assert r.returncode == 0, r.stderr
    X_w = points(rng, scales[0][:3, :3] @ center_n + scales[0][:3, 3], spread=0.5)
    check_model(tmp_path / "s" / "sparse" / "0", X_w,
                {n: project_source(K, w, X_w) for n, (K, w) in zip(names, cams)})
    summary = import_scene("monosdf", path, tmp_path / "s2")
    assert summary.images_placed == 2 and summary.model_dir == tmp_path / "s2" / "sparse" / "0"


# ----------------------------------------------------------------------------------------------------
# real data (../shared/data; skipped when absent)


def _centres(views):
    return np.array([invert_pose(v.cam_from_world)[:, 3] for v in views])


def _in_image(v, X):
    Xc = X @ v.cam_from_world[:, :3].T + v.cam_from_world[:, 3]
    uv = Xc[:, :2] / Xc[:, 2:] * np.diag(v.K)[:2] + v.K[:2, 2]
    return (Xc[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= v.width) & (uv[:, 1] >= 0) & (uv[:, 1] <= v.height)


@pytest.mark.realdata
def test_real_fountain(tmp_path):
    d = shared_dataset("fountain_small")
    views = import_log(d / "key.log", d / "intrinsics.txt", image_dir=d / "image")
    assert len(views) == 33
    assert views[0].name == sorted(p.name for p in (d / "image").iterdir())[0]
    assert all((v.width, v.height) == (640, 480) for v in views)
    np.testing.assert_allclose(views[0].K, [[525, 0, 320.0], [0, 525, 240.0], [0, 0, 1]])
    # mesh depth through the imported camera agrees with the sensor depth (depth pairs by sorted order)
    import open3d as o3d

    V = np.asarray(o3d.io.read_triangle_mesh(str(d / "mesh.ply")).vertices)
    depths = sorted((d / "depth").iterdir())
    assert min(_in_image(v, V).mean() for v in views) > 0.25  # the fountain is in view of every frame
    for k in (0, 16):
        v = views[k]
        D = cv2.imread(str(depths[k]), cv2.IMREAD_UNCHANGED).astype(np.float64) / 1000.0
        Xc = V @ v.cam_from_world[:, :3].T + v.cam_from_world[:, 3]
        inside = _in_image(v, V)
        uv = Xc[inside, :2] / Xc[inside, 2:] * np.diag(v.K)[:2] + v.K[:2, 2]
        ij = np.minimum(np.floor(uv).astype(int), [639, 479])  # COLMAP pixel (i, j) spans [i, i+1)
        z, dd = Xc[inside, 2], D[ij[:, 1], ij[:, 0]]
        rel = np.abs(z - dd)[dd > 0] / dd[dd > 0]
        assert np.median(rel) < 0.05, (k, np.median(rel))
    rec = pycolmap.Reconstruction(str(write_known_model(tmp_path / "s", views)))
    assert len(rec.images) == 33 and len(rec.cameras) == 1


@pytest.mark.realdata
def test_real_dtu_monosdf():
    d = shared_dataset("dtu_scan24_monosdf")
    with pytest.raises(SceneError):  # K is for 1600x1200, images are 384x384
        import_cameras("monosdf", d / "cameras.npz")
    views = import_cameras("monosdf", d / "cameras.npz", source_size=(1600, 1200))
    assert len(views) == 49 and views[0].name == "000000_rgb.png" and views[-1].name == "000048_rgb.png"
    assert all((v.width, v.height) == (384, 384) for v in views)
    r = np.linalg.norm(_centres(views), axis=1)
    assert np.all((r > 1) & (r < 3))
    assert all(_in_image(v, np.zeros((1, 3)))[0] for v in views)  # the unit-sphere object is in view
    fx = np.array([v.K[0, 0] for v in views])
    assert np.allclose(fx, 2892.33 * 384 / 1200, rtol=1e-3)
    world = import_cameras("monosdf", d / "cameras.npz", source_size=(1600, 1200), normalize=False)
    assert np.linalg.norm(_centres(world), axis=1).mean() > 100  # DTU world is in mm


@pytest.mark.realdata
def test_real_middlebury():
    d = shared_dataset("middlebury_temple_sparse")
    views = import_middlebury(d / "templeSR_par.txt")
    assert len(views) == 16 and views[0].name == "templeSR0001.png"
    np.testing.assert_allclose(views[0].K, [[1520.4, 0, 302.82], [0, 1525.9, 247.37], [0, 0, 1]])
    bbox = np.array([[-0.073568, 0.021728, -0.012445], [0.028855, 0.181892, 0.062736]])
    c = _centres(views)
    ring = c - bbox.mean(0)
    rad = np.linalg.norm(ring, axis=1)
    assert np.ptp(rad) / rad.mean() < 0.2  # on a ring around the object
    corners = np.array([[bbox[i, 0], bbox[j, 1], bbox[k, 2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    assert all(_in_image(v, corners).all() for v in views)


@pytest.mark.realdata
def test_real_redkitchen(tmp_path):
    d = shared_dataset("redkitchen")
    views = import_7scenes(d, d / "color-intrinsics.txt")
    assert len(views) == 50 and views[1].name == "frame-000010.color.jpg"
    np.testing.assert_allclose(views[0].K, [[525, 0, 320.5], [0, 525, 240.5], [0, 0, 1]])
    steps = np.linalg.norm(np.diff(_centres(views), axis=0), axis=1)
    assert steps.max() < 0.5  # every 10th frame of a hand-held 30 Hz sequence
    summary = import_scene("7scenes", d, tmp_path / "s", intrinsics=d / "color-intrinsics.txt")
    sc = load_scene(tmp_path / "s")
    assert len(sc.image_names) == 50 and summary.images_placed == 50
    assert len(sc.known_reconstruction().images) == 50
