"""Synthetic scene generator: determinism, GT consistency, COLMAP model, texture, analytic depth."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from murre.scene import invert_pose, project_points
from murre.scene.synthetic import SyntheticSceneConfig, generate_scene, load_synthetic_scene

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    return generate_scene(tmp_path_factory.mktemp("room"), SyntheticSceneConfig(seed=7, kind="room", num_views=4))


@pytest.fixture(scope="module")
def obj(tmp_path_factory):
    return generate_scene(tmp_path_factory.mktemp("object"), SyntheticSceneConfig(seed=11, kind="object", num_views=4))


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _pixel_rays(v):
    """World ray directions with camera z = 1 through all pixel centres (H, W, 3), and the centre."""
    jj, ii = np.mgrid[0:v.height, 0:v.width]
    K = v.K
    d_cam = np.stack([(ii + 0.5 - K[0, 2]) / K[0, 0], (jj + 0.5 - K[1, 2]) / K[1, 1], np.ones(ii.shape)], -1)
    R = v.cam_from_world[:, :3]
    return d_cam @ R, invert_pose(v.cam_from_world)[:, 3]


# ----------------------------------------------------------------------------------------------

def test_layout(room):
    names = set(_files(room.root))
    expected = {f"images/view_{k:03d}.png" for k in range(4)} | {f"depth/view_{k:03d}.npy" for k in range(4)}
    expected |= {"gt_mesh.ply", "cameras.json"}
    assert expected <= names
    assert {n for n in names if not n.startswith("sparse_gt/0/")} == expected
    assert not (room.root / "sparse").exists()  # images-only by default
    d = np.load(room.root / "depth" / "view_000.npy")
    assert d.dtype == np.float32 and d.shape == (240, 320)
    import cv2

    im = cv2.imread(str(room.root / "images" / "view_000.png"), cv2.IMREAD_UNCHANGED)
    assert im.dtype == np.uint8 and im.shape == (240, 320, 3)


def test_determinism(tmp_path):
    cfg = SyntheticSceneConfig(seed=5, kind="object", num_views=3, width=160, height=120)
    a = _files(generate_scene(tmp_path / "a", cfg).root)
    b = _files(generate_scene(tmp_path / "b", SyntheticSceneConfig(**vars(cfg))).root)
    assert a.keys() == b.keys()
    for k in a:
        assert a[k] == b[k], k
    c = _files(generate_scene(tmp_path / "c", SyntheticSceneConfig(**{**vars(cfg), "seed": 6})).root)
    assert c["images/view_000.png"] != a["images/view_000.png"]
    assert c["depth/view_000.npy"] != a["depth/view_000.npy"]
    # regenerating into an existing synthetic scene replaces it; a foreign non-empty folder is refused
    generate_scene(tmp_path / "a", SyntheticSceneConfig(**{**vars(cfg), "num_views": 2}))
    assert sorted(p.name for p in (tmp_path / "a" / "images").iterdir()) == ["view_000.png", "view_001.png"]
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("x")
    with pytest.raises(FileExistsError):
        generate_scene(tmp_path / "foreign", cfg)


@pytest.mark.parametrize("which", ["room", "obj"])
def test_gt_depth_consistent_across_views(which, request):
    scene = request.getfixturevalue(which)
    v0, v1 = scene.views[0], scene.views[1]
    D0, D1 = scene.load_depth(v0.name).astype(np.float64), scene.load_depth(v1.name).astype(np.float64)
    assert (D0 >= 0).all() and (D1 >= 0).all()
    if which == "room":
        assert (D0 > 0).all() and (D1 > 0).all()  # closed room: every pixel sees a surface
    else:
        assert 0.05 < (D0 > 0).mean() < 1.0  # sky is 0
    d, C = _pixel_rays(v0)
    X = (C + d * D0[..., None])[D0 > 0]
    uv, z = project_points(v1.K, v1.cam_from_world, X)
    # inverse depth is affine in the image over a plane: interpolate it bilinearly between the four
    # pixel centres around the projection, where they all see the same surface
    x, y = uv[:, 0] - 0.5, uv[:, 1] - 0.5
    i0, j0 = np.floor(x).astype(int), np.floor(y).astype(int)
    ok = (z > 0) & (i0 >= 0) & (j0 >= 0) & (i0 < v1.width - 1) & (j0 < v1.height - 1)
    i0, j0, x, y, z = i0[ok], j0[ok], x[ok], y[ok], z[ok]
    q = np.stack([D1[j0, i0], D1[j0, i0 + 1], D1[j0 + 1, i0], D1[j0 + 1, i0 + 1]], 1)
    same = (q.min(1) > 0) & (q.max(1) < 1.01 * q.min(1))
    fx, fy = (x - i0)[same], (y - j0)[same]
    inv = 1.0 / q[same]
    inv_i = (inv[:, 0] * (1 - fx) + inv[:, 1] * fx) * (1 - fy) + (inv[:, 2] * (1 - fx) + inv[:, 3] * fx) * fy
    rel = np.abs(1.0 / inv_i - z[same]) / z[same]
    assert same.sum() > 5000
    assert np.median(rel) < 1e-3
    assert np.mean(rel < 1e-3) > 0.6  # most co-visible pixels agree; the rest are occlusions / edges


def test_colmap_model_matches_cameras_json(room, tmp_path):
    import pycolmap

    doc = json.loads((room.root / "cameras.json").read_text())
    assert doc["seed"] == 7 and doc["width"] == 320 and doc["height"] == 240
    assert doc["config"]["kind"] == "room" and doc["config"]["num_views"] == 4
    rec = pycolmap.Reconstruction(str(room.root / "sparse_gt" / "0"))
    assert rec.num_images() == len(doc["views"]) == 4
    by_name = {img.name: img for img in rec.images.values()}
    for v in doc["views"]:
        img = by_name[v["name"]]
        cam = rec.cameras[img.camera_id]
        assert (cam.width, cam.height) == (320, 240)
        np.testing.assert_allclose(cam.calibration_matrix(), v["K"], atol=1e-9)
        np.testing.assert_allclose(img.cam_from_world().matrix(), v["cam_from_world"], atol=1e-9)
        np.testing.assert_allclose(invert_pose(np.array(v["cam_from_world"]))[:, 3], v["center"], atol=1e-9)
    # the loader gives the same views
    loaded = load_synthetic_scene(room.root)
    assert [v.name for v in loaded.views] == [v.name for v in room.views]
    for a, b in zip(loaded.views, room.views):
        np.testing.assert_allclose(a.cam_from_world, b.cam_from_world, atol=1e-12)
        np.testing.assert_allclose(a.K, b.K, atol=1e-12)
    assert loaded.config == room.config
    # known-camera option: sparse/0 holds the same model
    s = generate_scene(tmp_path / "k", SyntheticSceneConfig(seed=7, num_views=2, width=64, height=48,
                                                             write_known_cameras=True))
    assert s.known_model_dir is not None
    rk = pycolmap.Reconstruction(str(s.known_model_dir))
    rg = pycolmap.Reconstruction(str(s.gt_model_dir))
    for iid, img in rg.images.items():
        np.testing.assert_allclose(rk.images[iid].cam_from_world().matrix(), img.cam_from_world().matrix())


def test_gt_mesh(room):
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(str(room.mesh_path))
    assert len(m.triangles) > 100 and m.has_vertex_colors()
    lo, hi = np.asarray(room.scene_info["room_min"]), np.asarray(room.scene_info["room_max"])
    np.testing.assert_allclose(m.get_min_bound(), lo, atol=1e-9)
    np.testing.assert_allclose(m.get_max_bound(), hi, atol=1e-9)


@pytest.mark.parametrize("which", ["room", "obj"])
def test_images_have_texture(which, request):
    import cv2

    scene = request.getfixturevalue(which)
    sift = cv2.SIFT_create()
    for v in scene.views:
        im = cv2.imread(str(scene.image_path(v.name)), cv2.IMREAD_GRAYSCALE)
        assert len(sift.detect(im, None)) > 200, v.name


def test_empty_room_depth_is_analytic(tmp_path):
    """Inside an empty box every pixel-centre ray hits the nearest of the six planes."""
    s = generate_scene(tmp_path / "e", SyntheticSceneConfig(seed=3, kind="room", num_objects=0, num_views=2,
                                                             room_size=(6.0, 5.0, 3.0)))
    lo, hi = np.asarray(s.scene_info["room_min"]), np.asarray(s.scene_info["room_max"])
    np.testing.assert_allclose(lo, [-3.0, -2.5, 0.0])
    np.testing.assert_allclose(hi, [3.0, 2.5, 3.0])
    for v in s.views:
        d, C = _pixel_rays(v)  # z_cam = 1, so the ray parameter is the planar depth
        with np.errstate(divide="ignore"):
            t = np.stack([(b - C[a]) / d[..., a] for a in range(3) for b in (lo[a], hi[a])], -1)
        t[~(t > 0)] = np.inf
        z = t.min(-1)
        D = s.load_depth(v.name).astype(np.float64)
        assert np.max(np.abs(D - z) / z) < 1e-4
        # the floor (z = 0) alone, where it is the surface hit
        t_floor = -C[2] / d[..., 2]
        floor = np.isclose(z, t_floor) & (t_floor > 0)
        assert floor.mean() > 0.1
        assert np.max(np.abs(D[floor] - t_floor[floor]) / t_floor[floor]) < 1e-4


def test_ground_plane_depth_is_analytic(obj):
    """Object scene: where the ground disk is hit outside the objects' region, depth is the plane's."""
    info = obj.scene_info
    assert info["ground_z"] == 0.0
    for v in obj.views[:2]:
        d, C = _pixel_rays(v)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (info["ground_z"] - C[2]) / d[..., 2]
        P = C + d * t[..., None]
        r = np.hypot(P[..., 0], P[..., 1])
        cand = (t > 0) & (r > info["object_region_radius"] + 0.2) & (r < info["ground_radius"] - 0.2)
        D = obj.load_depth(v.name).astype(np.float64)
        rel = np.abs(D[cand] - t[cand]) / t[cand]
        assert cand.sum() > 1000
        assert np.mean(rel < 1e-4) > 0.7  # the rest is occluded by objects
        assert not np.any(D[cand] > t[cand] * (1 + 1e-4))  # nothing is seen through the ground
        assert np.all(D[cand] > 0)


def test_cli(tmp_path):
    out = tmp_path / "cli"
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "make_synthetic_scene.py"), str(out), "--seed", "2",
                        "--views", "2", "--width", "64", "--height", "48", "--kind", "object", "--known-cameras"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert len(r.stdout.strip().splitlines()) == 1 and "2 views 64x48" in r.stdout
    assert (out / "sparse" / "0").is_dir() and (out / "images" / "view_001.png").is_file()
    doc = json.loads((out / "cameras.json").read_text())
    assert doc["seed"] == 2 and doc["config"]["kind"] == "object" and len(doc["views"]) == 2


def test_bad_config(tmp_path):
    with pytest.raises(ValueError):
        generate_scene(tmp_path / "x", SyntheticSceneConfig(kind="forest"))
    with pytest.raises(ValueError):
        generate_scene(tmp_path / "x", SyntheticSceneConfig(num_views=0))
