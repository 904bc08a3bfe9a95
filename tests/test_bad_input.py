"""Bad input: each case works end to end or stops with a one-line error naming the file (exit code 2).

One synthetic scene with known cameras carries the awkward-but-valid cases at once (grayscale, RGBA and
16-bit PNGs, EXIF-rotated JPEGs, mixed image sizes, names with spaces and dots, a view no SfM point
lands in) and is reconstructed once; each case has its own test against that run.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from murre.reconstruct import load_config, reconstruct
from murre.scene import KnownView, SceneError, read_model, reconstruction_from_views, write_known_model, write_model
from murre.scene.synthetic import SyntheticSceneConfig, generate_scene

REPO = Path(__file__).resolve().parents[1]
FAST = ["fusion=coarse", "evaluation.num_samples=30000", "progress=false"]
N = 8
CASES = {  # view index -> what is done to it
    0: "gray", 1: "rgba", 2: "png16", 3: "exif", 4: "half_size", 5: "spaces_dots", 6: "no_points", 7: "plain",
}
RENAMED = "my view.v1.2.png"  # index 5


def _cli(*args, timeout=300):
    return subprocess.run([sys.executable, str(REPO / "scripts" / "reconstruct.py"), *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


def _one_line_error(r, needle: str):
    err = r.stderr.strip()
    assert r.returncode == 2, (r.returncode, err[-2000:])
    assert err.startswith("error:") and len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert needle in err, err


def _write_exif_jpeg(path: Path, rgb: np.ndarray, orientation: int = 6) -> None:
    from PIL import Image

    im = Image.fromarray(rgb)
    exif = Image.Exif()
    exif[0x0112] = orientation  # "rotate 90 CW to display": a viewer would show it transposed
    im.save(path, quality=95, exif=exif)


@pytest.fixture(scope="module")
def awkward(tmp_path_factory):
    root = tmp_path_factory.mktemp("awkward")
    scene = root / "scene"
    syn = generate_scene(scene, SyntheticSceneConfig(seed=5, kind="object", num_views=N, width=224, height=168,
                                                     write_known_cameras=True))
    img_dir = scene / "images"
    views: list[KnownView] = []
    rng = np.random.default_rng(0)
    for i, v in enumerate(syn.views):
        bgr = cv2.imread(str(img_dir / v.name))
        name, K, w, h = v.name, v.K.copy(), v.width, v.height
        case = CASES[i]
        if case == "gray":
            cv2.imwrite(str(img_dir / name), cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
        elif case == "rgba":
            cv2.imwrite(str(img_dir / name), np.dstack([bgr, np.full(bgr.shape[:2], 255, np.uint8)]))
        elif case == "png16":
            cv2.imwrite(str(img_dir / name), bgr.astype(np.uint16) * 257)
        elif case == "exif":
            (img_dir / name).unlink()
            name = name.replace(".png", ".jpg")
            _write_exif_jpeg(img_dir / name, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        elif case == "half_size":
            w, h = v.width * 3 // 4, v.height * 3 // 4
            cv2.imwrite(str(img_dir / name), cv2.resize(bgr, (w, h), interpolation=cv2.INTER_AREA))
            K[0] *= w / v.width  # COLMAP pixel convention: K scales exactly with the image
            K[1] *= h / v.height
        elif case == "spaces_dots":
            (img_dir / name).rename(img_dir / RENAMED)
            (scene / "depth" / f"{Path(name).stem}.npy").rename(scene / "depth" / f"{Path(RENAMED).stem}.npy")
            name = RENAMED
        elif case == "no_points":
            cv2.imwrite(str(img_dir / name), (rng.random(bgr.shape) * 255).astype(np.uint8))
        views.append(KnownView(name=name, width=w, height=h, K=K, cam_from_world=v.cam_from_world))
    write_known_model(scene, views)
    write_model(reconstruction_from_views(views), scene / "sparse_gt" / "0")
    logs = []
    res = reconstruct(scene, load_config(FAST), log=logs.append)
    return scene, res, logs, views


def _meta(res, name):
    return json.loads((res.work_dir / "depth" / f"{name}.json").read_text())


def test_grayscale_rgba_and_16bit_pngs_work(awkward):
    scene, res, logs, views = awkward
    rec = read_model(res.work_dir / "sfm" / "model")
    names = {im.name for im in rec.images.values()}
    assert all(v.name in names for v in views)
    from murre.scene.images import read_rgb

    for i in (0, 1, 2):
        img = read_rgb(scene / "images" / views[i].name)
        assert img.shape == (168, 224, 3) and img.dtype == np.float32
        assert 20 / 255 < img.mean() < 235 / 255  # 16-bit scaled to [0, 1], not clipped to white
        assert (res.work_dir / "depth" / f"{views[i].name}.npy").is_file()
    png16 = read_rgb(scene / "images" / views[2].name)
    assert png16.std() > 10 / 255


def test_exif_rotated_jpeg_keeps_the_raw_pixel_grid(awkward):
    """COLMAP ignores EXIF orientation; the depth stage, fusion and report must too (same pixel grid)."""
    scene, res, logs, views = awkward
    from PIL import Image

    v = views[3]
    with Image.open(scene / "images" / v.name) as im:
        assert im.getexif().get(0x0112) == 6
    from murre.scene.images import read_rgb

    assert read_rgb(scene / "images" / v.name).shape[:2] == (v.height, v.width)  # not transposed
    rec = read_model(res.work_dir / "sfm" / "model")
    img = next(im for im in rec.images.values() if im.name == v.name)
    cam = rec.cameras[img.camera_id]
    assert (cam.width, cam.height) == (v.width, v.height)
    assert img.num_points3D > 20  # features at the right places: triangulated with the known (raw-grid) pose
    assert np.load(res.work_dir / "depth" / f"{v.name}.npy").shape == (v.height, v.width)


def test_mixed_image_sizes(awkward):
    scene, res, logs, views = awkward
    v = views[4]
    d = np.load(res.work_dir / "depth" / f"{v.name}.npy")
    assert d.shape == (v.height, v.width) == (126, 168)
    assert (d > 0).mean() > 0.5
    rec = read_model(res.work_dir / "sfm" / "model")
    assert rec.num_cameras() >= 2
    assert res.metrics["depth"]["views"][v.name]["abs_rel"] < 0.5


def test_names_with_spaces_and_dots(awkward):
    scene, res, logs, views = awkward
    assert (res.work_dir / "depth" / f"{RENAMED}.npy").is_file()
    assert (res.work_dir / "sparse" / f"{RENAMED}.npz").is_file()
    assert RENAMED in res.metrics["depth"]["views"]  # GT found by stem "my view.v1.2"
    assert "my view.v1.2.png" in (res.work_dir / "report.html").read_text()


def test_view_without_sfm_points(awkward):
    scene, res, logs, views = awkward
    v = views[6]
    meta = _meta(res, v.name)
    assert "SfM point" in meta["settings"]["note"]
    assert not np.load(res.work_dir / "depth" / f"{v.name}.npy").any()
    assert any(v.name in line and "SfM point" in line for line in logs)
    assert v.name in res.summary["empty_views"]
    assert res.mesh_path is not None and res.metrics["mesh"]


def test_nan_in_a_depth_file(awkward, tmp_path):
    """fuse.py / fuse_work_dir read depth files as they are: NaN is missing depth, with a warning naming
    the file.  reconstruct notices that the file is not the one its depth stage wrote and recomputes it."""
    from murre.reconstruct import FusionOptions, fuse_work_dir

    scene, res, logs, views = awkward
    work = tmp_path / "w"
    shutil.copytree(res.work_dir, work)
    reconstruct(scene, load_config(FAST + [f"work_dir={work}", "report.enabled=false"]), log=lambda s: None)
    p = work / "depth" / f"{views[7].name}.npy"
    good = np.load(p)
    d = good.copy()
    d[::2] = np.nan
    np.save(p, d)
    logs = []
    fuse_work_dir(work, FusionOptions(method="tsdf"), log=logs.append, progress=False)
    assert any(str(p) in line and "NaN" in line for line in logs)
    out = reconstruct(scene, load_config(FAST + [f"work_dir={work}", "report.enabled=false"]), log=logs.append)
    assert out.stages["depth"]["computed"] == 1 and not out.stages["fusion"]["cached"]
    assert np.array_equal(np.load(p), good)  # the edited file was replaced by the stage's own result
    assert out.mesh_path is not None


def test_output_folder_of_a_run_that_died(awkward, tmp_path):
    scene, res, logs, views = awkward
    work = tmp_path / "w"
    shutil.copytree(res.work_dir, work)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    import socket

    (work / ".lock").write_text(json.dumps({"pid": int(dead.stdout), "host": socket.gethostname()}))
    (work / ".tmp_mesh.ply.abc.ply").write_bytes(b"ply\nhalf")
    (work / "depth" / ".tmp_x.npy").write_bytes(b"\x93NUMPY")
    a, b = views[0].name, views[7].name
    (work / "depth" / f"{a}.json").unlink()  # died before the sidecar: unfinished
    full = (work / "depth" / f"{b}.npy").read_bytes()
    (work / "depth" / f"{b}.npy").write_bytes(full[: len(full) // 2])  # truncated although the sidecar exists
    (work / "run.json").write_text("{ not json")
    out = reconstruct(scene, load_config(FAST + [f"work_dir={work}", "report.enabled=false"]), log=lambda s: None)
    assert out.stages["depth"]["computed"] == 2
    assert np.array_equal(np.load(work / "depth" / f"{b}.npy"), np.load(res.work_dir / "depth" / f"{b}.npy"))
    assert not list(work.glob(".tmp_*")) and not list((work / "depth").glob(".tmp_*"))
    assert not (work / ".lock").exists()


def test_folder_in_use_by_a_live_run(awkward, tmp_path):
    scene, res, logs, views = awkward
    work = tmp_path / "w"
    work.mkdir()
    import socket

    (work / ".lock").write_text(json.dumps({"pid": os.getppid(), "host": socket.gethostname()}))
    with pytest.raises(SceneError, match=r"\.lock: another murre run \(pid \d+"):
        reconstruct(scene, load_config(FAST + [f"work_dir={work}"]), log=lambda s: None)


def test_corrupt_depth_file_in_fuse_script(awkward, tmp_path):
    scene, res, logs, views = awkward
    work = tmp_path / "w"
    shutil.copytree(res.work_dir, work)
    bad = work / "depth" / f"{views[7].name}.npy"
    bad.write_bytes(b"\x93NUMPY\x01\x00garbage")
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "fuse.py"), str(scene), f"work_dir={work}",
                        "progress=false"], capture_output=True, text=True, timeout=300)
    _one_line_error(r, str(bad))


def test_empty_images_folder(tmp_path):
    (tmp_path / "images").mkdir()
    _one_line_error(_cli(tmp_path, "progress=false"), "no images found")


@pytest.mark.parametrize("content", [b"", b"definitely not a PNG"], ids=["zero_byte", "corrupt"])
def test_zero_byte_or_corrupt_image(tmp_path, content):
    img = np.random.default_rng(0).integers(0, 255, (64, 96, 3), dtype=np.uint8)
    (tmp_path / "images").mkdir()
    for i in range(3):
        cv2.imwrite(str(tmp_path / "images" / f"ok_{i}.png"), img)
    (tmp_path / "images" / "bad one.png").write_bytes(content)
    _one_line_error(_cli(tmp_path, "progress=false"), "bad one.png")


def _jpeg_scene(tmp_path, n=3):
    rng = np.random.default_rng(0)
    (tmp_path / "images").mkdir()
    for i in range(n):
        img = cv2.GaussianBlur((rng.random((120, 160, 3)) * 255).astype(np.uint8), (5, 5), 2)
        cv2.imwrite(str(tmp_path / "images" / f"v{i}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    return tmp_path / "images"


def test_truncated_jpeg(tmp_path):
    """OpenCV decodes a truncated JPEG with a grey tail and a warning naming no file: refused, named."""
    images = _jpeg_scene(tmp_path)
    bad = images / "v1.jpg"
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])
    assert cv2.imread(str(bad)) is not None  # (what made it pass before)
    _one_line_error(_cli(tmp_path, "progress=false"), f"{bad}: truncated JPEG")


def test_jpeg_with_trailing_data_is_fine(tmp_path):
    """Bytes after the end-of-image marker (phones append motion-photo data) do not make a JPEG truncated."""
    from murre.scene.images import verify_image

    images = _jpeg_scene(tmp_path, 1)
    p = images / "v0.jpg"
    p.write_bytes(p.read_bytes() + b"\x00MOTIONPHOTO" * 500)
    verify_image(p)
    png = tmp_path / "x.png"  # a truncated PNG OpenCV refuses itself
    cv2.imwrite(str(png), np.zeros((64, 64, 3), np.uint8) + 7)
    png.write_bytes(png.read_bytes()[:60])
    with pytest.raises(SceneError, match="cannot decode"):
        from murre.sfm.pipeline import check_images

        check_images(tmp_path, ["x.png"])


def _known_text_scene(tmp_path, n=3):
    """A tiny scene with a known-camera text model (PINHOLE, one camera per image)."""
    rng = np.random.default_rng(1)
    (tmp_path / "images").mkdir()
    views = []
    for i in range(n):
        cv2.imwrite(str(tmp_path / "images" / f"v{i}.png"), (rng.random((48, 64, 3)) * 255).astype(np.uint8))
        K = np.array([[60.0 + i, 0, 32], [0, 60.0 + i, 24], [0, 0, 1]])
        T = np.eye(4)[:3]
        T[0, 3] = 0.1 * i
        views.append(KnownView(f"v{i}.png", 64, 48, K, T))
    write_known_model(tmp_path, views, text=True)
    return tmp_path / "sparse" / "0"


def test_known_camera_with_negative_focal_length(tmp_path):
    """Used to surface as "no verified matches" after feature extraction and matching."""
    from murre.sfm import SfmOptions, run_sfm

    model = _known_text_scene(tmp_path)
    lines = (model / "cameras.txt").read_text().splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith("2 "))
    tok = lines[i].split()
    tok[4] = str(-float(tok[4]))
    lines[i] = " ".join(tok)
    (model / "cameras.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(SceneError) as e:
        run_sfm(tmp_path, SfmOptions(), log=lambda s: None)
    msg = str(e.value)
    assert "camera 2" in msg and "'v1.png'" in msg and "focal length must be positive" in msg, msg
    assert not (tmp_path / "murre" / "sfm" / "database.db").exists()  # found before any SfM work


def test_known_model_with_a_duplicated_image_id(tmp_path):
    """pycolmap stops on it with a bare "Check failed: inserted"."""
    from murre.scene import load_scene

    model = _known_text_scene(tmp_path)
    lines = (model / "images.txt").read_text().splitlines()
    data = [k for k, line in enumerate(lines) if line and not line.startswith("#")]
    first, second = data[0], data[2]  # image lines (each is followed by its POINTS2D line)
    tok = lines[second].split()
    tok[0] = lines[first].split()[0]
    lines[second] = " ".join(tok)
    (model / "images.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(SceneError, match=rf"images.txt: line {second + 1}: image id 1 appears twice \(first on line {first + 1}\)"):
        load_scene(tmp_path).known_reconstruction()


# ------------------------------------------------------------------------------------------ COLMAP model files
def _known_binary_scene(tmp_path, n=3):
    """A tiny scene with a known-camera binary model (what write_known_model writes: rigs, frames too)."""
    model = _known_text_scene(tmp_path, n)
    shutil.rmtree(model)
    write_model(_one_camera_model(n), model)
    return model


def _one_camera_model(n):
    """``n`` views sharing one PINHOLE camera, as in the issue (a four-byte cut takes cy)."""
    views = [KnownView(f"v{i}.png", 64, 48, np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]]),
                       np.hstack([np.eye(3), [[0.1 * i], [0], [0]]])) for i in range(n)]
    return reconstruction_from_views(views)


@pytest.mark.parametrize("keep", [-4, 20], ids=["4_bytes_short", "cut_to_20_bytes"])
def test_truncated_cameras_bin(tmp_path, keep):
    """Four bytes short, cameras.bin was read with a wrong cy and the run went on (exit 0); cut to 20 bytes,
    the error blamed "focal length 0".  Its length is checked against COLMAP's layout first."""
    model = _known_binary_scene(tmp_path)
    cams = model / "cameras.bin"
    data = cams.read_bytes()
    cams.write_bytes(data[:keep] if keep > 0 else data[:len(data) + keep])
    r = _cli(tmp_path, "progress=false")
    _one_line_error(r, f"{cams}: ")
    assert "focal length" not in r.stderr and ("truncated" in r.stderr or "declares 1 camera(s)" in r.stderr), r.stderr
    assert not (tmp_path / "murre" / "sfm" / "database.db").exists()  # refused before any SfM work


def test_colmap_binary_models_are_checked_for_length_and_consistency(tmp_path):
    import pycolmap

    model = _known_binary_scene(tmp_path)
    src = tmp_path / "model_ok"
    shutil.copytree(model, src)

    def damaged(name, how):
        shutil.rmtree(model)
        shutil.copytree(src, model)
        how(model / name)
        with pytest.raises(SceneError) as e:
            read_model(model)
        return str(e.value)

    assert "images.bin: truncated" in damaged("images.bin", lambda p: p.write_bytes(p.read_bytes()[:-1]))
    assert "images.bin: 2 byte(s) after the last of its 3 image(s)" in damaged(
        "images.bin", lambda p: p.write_bytes(p.read_bytes() + b"\0\0"))
    assert "points3D.bin: declares 5 point(s)" in damaged(
        "points3D.bin", lambda p: p.write_bytes((5).to_bytes(8, "little") + b"\1" * 30))
    msg = damaged("frames.bin", lambda p: p.unlink())  # pycolmap: a bare "unordered_map::at"
    assert "images.bin: image 'v0.png' (id 1) is in no frame of frames.bin" in msg, msg
    msg = damaged("points3D.bin", lambda p: p.unlink())
    assert "incomplete COLMAP model: points3D.bin missing" in msg, msg

    # a model with points, tracks and distorted cameras (what SfM writes) passes, in both formats
    rec = pycolmap.Reconstruction(str(src))
    for iid, img in rec.images.items():
        rec.image(iid).points2D = pycolmap.Point2DList([pycolmap.Point2D(np.array([5.0 + k, 6.0])) for k in range(4)])
    for k in range(4):
        tr = pycolmap.Track()
        for iid in rec.images:
            tr.add_element(iid, k)
        rec.add_point3D(np.array([0.0, 0.0, 1.0 + k]), tr)
    full = tmp_path / "full"
    full.mkdir()
    rec.write_binary(str(full))
    assert read_model(full).num_points3D() == 4
    (tmp_path / "full_txt").mkdir()
    rec.write_text(str(tmp_path / "full_txt"))
    assert read_model(tmp_path / "full_txt").num_points3D() == 4
    # a track element pointing past its image's keypoints
    pts = (full / "points3D.bin").read_bytes()
    (full / "points3D.bin").write_bytes(pts[:-4] + (9).to_bytes(4, "little"))
    with pytest.raises(SceneError, match=r"points3D.bin: point \d+ is seen as keypoint 9 of image 'v\d.png', which has 4"):
        read_model(full)


@pytest.mark.parametrize("edit, needle", [
    ("drop_points2d", "has no POINTS2D line after it"),  # COLMAP silently dropped the last image
    ("short_camera", "camera model PINHOLE takes 4 parameters, the line has 3"),
    ("bad_number", "line 5: width '6x4' is not an integer"),
    ("unknown_camera", "uses camera 7, which cameras.txt does not define"),
])
def test_colmap_text_models_are_checked_line_by_line(tmp_path, edit, needle):
    model = _known_text_scene(tmp_path)
    if edit == "drop_points2d":
        images = model / "images.txt"  # the last image's (empty) POINTS2D line cut off
        images.write_text(images.read_text().rstrip("\n") + "\n")
    elif edit in ("short_camera", "bad_number"):
        cams = model / "cameras.txt"
        lines = cams.read_text().splitlines()
        i = next(k for k, line in enumerate(lines) if line.startswith("2 "))
        lines[i] = lines[i].rsplit(" ", 1)[0] if edit == "short_camera" else lines[i].replace("PINHOLE 64", "PINHOLE 6x4")
        cams.write_text("\n".join(lines) + "\n")
    else:
        images = model / "images.txt"
        lines = images.read_text().splitlines()
        i = next(k for k, line in enumerate(lines) if line and not line.startswith("#"))
        tok = lines[i].split()
        tok[8] = "7"
        lines[i] = " ".join(tok)
        images.write_text("\n".join(lines) + "\n")
    with pytest.raises(SceneError, match=needle):
        read_model(model)


# ------------------------------------------------------------------------------------------ the images folder
def test_symlink_loop_and_dangling_link_in_images(tmp_path):
    """``ln -s .. images/loop`` turned 12 images into 492 and the run went on; a dangling link was
    skipped silently.  Loops are not followed and each kind of skipped entry is named once."""
    import warnings

    from murre.scene import list_images, load_scene
    from murre.scene.folder import SkippedFilesWarning

    scene = tmp_path / "scene"
    generate_scene(scene, SyntheticSceneConfig(seed=1, kind="object", num_views=12, width=32, height=24))
    names = sorted(p.name for p in (scene / "images").iterdir())
    (scene / "murre").mkdir()  # what a run leaves beside images/: more PNGs the loop would reach
    cv2.imwrite(str(scene / "murre" / "x.png"), np.zeros((8, 8, 3), np.uint8))
    os.symlink("..", scene / "images" / "loop")
    os.symlink("gone.png", scene / "images" / "dangling.png")
    ext = tmp_path / "ext"
    (ext / "deeper").mkdir(parents=True)
    cv2.imwrite(str(ext / "deeper" / "y.png"), np.zeros((8, 8, 3), np.uint8))
    os.symlink("../..", ext / "deeper" / "up")  # a loop below a followed link
    os.symlink(ext, scene / "images" / "more")
    logs = []
    s = load_scene(scene, log=logs.append)
    assert s.image_names == sorted(names + ["more/deeper/y.png"])
    assert len(logs) == 2, logs
    loop = next(line for line in logs if "symlink loop(s)" in line)
    assert loop.startswith(f"warning: {scene / 'images'}: skipped 2 symlink loop(s)") and "loop -> .." in loop, loop
    dangling = next(line for line in logs if "dangling symlink(s)" in line)
    assert "skipped 1 dangling symlink(s)" in dangling and "dangling.png -> gone.png" in dangling, dangling
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        assert list_images(scene / "images") == s.image_names
    assert sorted(str(x.message).split(": skipped ")[1].split(" (")[0] for x in w
                  if issubclass(x.category, SkippedFilesWarning)) == ["1 dangling symlink(s)", "2 symlink loop(s)"]


# ------------------------------------------------------------------------------------------ scripts
def _script(name, *args, timeout=300):
    return subprocess.run([sys.executable, str(REPO / "scripts" / name), *map(str, args)], capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.parametrize("args, needle", [
    (["--views", "1e9"], "--views 1000000000 --width 320 --height 240: the scene needs about "),
    (["--width", "200000", "--height", "100000"], "--views 12 --width 200000 --height 100000: the scene needs about "),
])
def test_synthetic_scene_too_large_is_refused(tmp_path, args, needle):
    """--views 1e9 used to run into the kernel's OOM killer."""
    r = _script("make_synthetic_scene.py", tmp_path / "out", *args)
    _one_line_error(r, needle)
    assert "TB of memory to render" in r.stderr and "available" in r.stderr, r.stderr
    assert not (tmp_path / "out").exists()


def test_synthetic_scene_that_does_not_fit_on_disk(tmp_path, monkeypatch):
    from murre.core.errors import ConfigError
    from murre.scene import synthetic

    cfg = SyntheticSceneConfig(num_views=5, width=64, height=48)
    fp = synthetic.scene_footprint(cfg)
    assert fp.disk >= 5 * 64 * 48 * (3 + 4)  # raw RGB and float32 depth per view at most
    monkeypatch.setattr(synthetic, "_free_disk", lambda p: fp.disk - 1)
    with pytest.raises(ConfigError, match=r"num_views=5, width=64, height=48: the scene needs about .* of disk"):
        generate_scene(tmp_path / "out", cfg)
    monkeypatch.setattr(synthetic, "_free_disk", lambda p: fp.disk)
    monkeypatch.setattr(synthetic, "available_bytes", lambda: fp.memory - 1)
    with pytest.raises(ConfigError, match="of memory to render"):
        generate_scene(tmp_path / "out", cfg)
    assert not (tmp_path / "out").exists()

