"""Fusion on exact synthetic depth: TSDF accuracy, per-view sizes, weights, floaters, chunks, points, PLY."""
from __future__ import annotations

import numpy as np
import pytest

from murre.fusion import (
    Bounds,
    FusionView,
    PointFusionOptions,
    PointStreamWriter,
    TsdfOptions,
    fuse_points,
    fuse_tsdf,
    read_depth_file,
    read_mesh_ply,
    read_points_ply,
    resolve_geometry,
    scene_bounds,
    write_mesh_ply,
)
from murre.scene import SceneError
from murre.scene.synthetic import SyntheticSceneConfig, generate_scene

QUIET = dict(log=lambda s: None, progress=False)


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    root = tmp_path_factory.mktemp("room")
    return generate_scene(root / "scene", SyntheticSceneConfig(seed=3, kind="room", num_views=6, width=160, height=120))


def _views(syn, folder, depth_fn=None, size_fn=None, scale=1.0):
    """FusionViews of the synthetic scene with its GT depth (optionally modified / resized / scaled)."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i, v in enumerate(syn.views):
        d = syn.load_depth(v.name).astype(np.float32) * scale
        if depth_fn is not None:
            d = depth_fn(i, d)
        if size_fn is not None and size_fn(i) is not None:
            d = cv2.resize(d, size_fn(i), interpolation=cv2.INTER_NEAREST)
        p = folder / f"{v.name}.npy"
        np.save(p, d)
        T = v.cam_from_world.copy()
        T[:, 3] *= scale
        out.append(FusionView(name=v.name, width=v.width, height=v.height, K=v.K, cam_from_world=T, depth_path=p,
                              image_path=syn.image_path(v.name)))
    return out


def _bounds(syn, scale=1.0):
    import open3d as o3d

    V = np.asarray(o3d.io.read_triangle_mesh(str(syn.mesh_path)).vertices) * scale
    return scene_bounds(V, percentile=0.0, margin=0.02)


def _dist_to_gt(syn, V, scale=1.0):
    import open3d as o3d

    gt = o3d.io.read_triangle_mesh(str(syn.mesh_path))
    gt.scale(scale, center=(0, 0, 0))
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(gt))
    return sc.compute_distance(o3d.core.Tensor(np.asarray(V, np.float32))).numpy()


def test_tsdf_exact_depth_is_accurate(room, tmp_path):
    views = _views(room, tmp_path)
    mesh = fuse_tsdf(views, _bounds(room), TsdfOptions(voxel_size=0.04, uncertainty_weights=False), **QUIET)
    assert len(mesh.triangles) > 1000 and mesh.colors is not None
    d = _dist_to_gt(room, mesh.vertices)
    assert np.median(d) < 0.1 * 0.04, np.median(d)  # COLMAP pixel convention handled (half a pixel = 1/4 voxel)
    assert np.percentile(d, 95) < 0.5 * 0.04
    assert mesh.stats["chunks"] == 1 and mesh.stats["blocks"] > 0


def test_per_view_sizes_and_intrinsics(room, tmp_path):
    # every other depth map at another resolution (and aspect): K is rescaled per view
    views = _views(room, tmp_path, size_fn=lambda i: (96, 80) if i % 2 else None)
    mesh = fuse_tsdf(views, _bounds(room), TsdfOptions(voxel_size=0.04, uncertainty_weights=False), **QUIET)
    d = _dist_to_gt(room, mesh.vertices)
    assert np.median(d) < 0.15 * 0.04


def test_scale_invariance_of_derived_sizes(room, tmp_path):
    """Arbitrary SfM scale: derived voxel / truncation / cut-off follow the scene; the mesh scales with it."""
    opt = TsdfOptions(voxel_divisions=96, min_voxel_footprint=0.0, uncertainty_weights=False)
    a = fuse_tsdf(_views(room, tmp_path / "a"), _bounds(room), opt, **QUIET)
    b = fuse_tsdf(_views(room, tmp_path / "b", scale=7.0), _bounds(room, 7.0), opt, **QUIET)
    assert b.stats["voxel_size"] == pytest.approx(7.0 * a.stats["voxel_size"], rel=1e-6)
    assert b.stats["depth_max"] == pytest.approx(7.0 * a.stats["depth_max"], rel=1e-6)
    assert abs(len(b.vertices) - len(a.vertices)) <= 0.02 * len(a.vertices)
    assert np.median(_dist_to_gt(room, b.vertices / 7.0)) < 0.1 * a.stats["voxel_size"]


def test_weighted_integration_matches_native_with_unit_weights(room, tmp_path):
    """Without uncertainty maps the weighted (torch) path integrates with unit weights: same mesh as Open3D's."""
    from scipy.spatial import cKDTree

    views = _views(room, tmp_path)
    native = fuse_tsdf(views, _bounds(room), TsdfOptions(voxel_size=0.05, floater_min_weight=0,
                                                         uncertainty_weights=False), **QUIET)
    custom = fuse_tsdf(views, _bounds(room), TsdfOptions(voxel_size=0.05, floater_min_weight=0,
                                                         uncertainty_weights=True), **QUIET)
    d, _ = cKDTree(native.vertices).query(custom.vertices)
    assert abs(len(custom.vertices) - len(native.vertices)) < 0.01 * len(native.vertices)
    assert np.median(d) < 1e-5 and np.percentile(d, 98) < 0.1 * 0.05


def test_uncertainty_weights_downweight_noisy_pixels(room, tmp_path):
    rng = np.random.default_rng(0)
    masks = {}

    def noisy(i, d):
        m = rng.random(d.shape) < 0.5
        masks[i] = m
        return np.where(m, d + rng.normal(0, 0.15, d.shape).astype(np.float32), d)

    views = _views(room, tmp_path, depth_fn=noisy)
    for i, v in enumerate(views):  # uncertainty: large where the noise is
        u = np.where(masks[i], 1.0, 0.0).astype(np.float32)
        p = tmp_path / f"{v.name}.uncertainty.npy"
        np.save(p, u)
        v.uncertainty_path = p
    base = dict(voxel_size=0.04, floater_min_weight=0)
    plain = fuse_tsdf(views, _bounds(room), TsdfOptions(**base, uncertainty_weights=False), **QUIET)
    weighted = fuse_tsdf(views, _bounds(room), TsdfOptions(**base, uncertainty_weights=True), **QUIET)
    e_plain = np.median(_dist_to_gt(room, plain.vertices))
    e_w = np.median(_dist_to_gt(room, weighted.vertices))
    assert e_w < 0.5 * e_plain, (e_w, e_plain)


@pytest.mark.parametrize("weighted", [False, True], ids=["native", "weighted"])
def test_floater_removal(room, tmp_path, weighted):
    """A patch of one view's depth pulled towards the camera: seen through by the other views -> dropped.
    (Weighted integration counts the views per voxel separately from the weights.)"""
    def floater(i, d):
        if i == 0:
            d = d.copy()
            d[30:90, 50:110] *= 0.5
        return d

    views = _views(room, tmp_path, depth_fn=floater)
    # weight_threshold 0.5: keep surfaces seen once (Open3D extracts voxels with weight > threshold)
    off = fuse_tsdf(views, _bounds(room), TsdfOptions(voxel_size=0.04, weight_threshold=0.5, floater_min_weight=0, uncertainty_weights=weighted),
                    **QUIET)
    on = fuse_tsdf(views, _bounds(room), TsdfOptions(voxel_size=0.04, weight_threshold=0.5, floater_min_weight=1.5,
                                                     floater_min_views=2, uncertainty_weights=weighted), **QUIET)
    far_off = (_dist_to_gt(room, off.vertices) > 0.2).sum()
    far_on = (_dist_to_gt(room, on.vertices) > 0.2).sum()
    assert far_off > 200
    assert far_on < 0.1 * far_off, (far_on, far_off)
    assert on.stats["floater_vertices_removed"] > 0


def test_chunked_fusion_equals_single_volume(room, tmp_path):
    from scipy.spatial import cKDTree

    views = _views(room, tmp_path)
    single = fuse_tsdf(views, _bounds(room), TsdfOptions(voxel_size=0.05, uncertainty_weights=False), **QUIET)
    n = single.stats["blocks"]
    chunked = fuse_tsdf(views, _bounds(room), TsdfOptions(voxel_size=0.05, max_blocks=max(8, n // 5), uncertainty_weights=False), **QUIET)
    assert chunked.stats["chunks"] >= 4
    assert abs(len(chunked.vertices) - len(single.vertices)) <= 0.002 * len(single.vertices)
    assert abs(len(chunked.triangles) - len(single.triangles)) <= 0.002 * len(single.triangles)
    d, _ = cKDTree(single.vertices).query(chunked.vertices)
    assert np.percentile(d, 99.5) < 1e-5


def test_point_fusion_consistency(room, tmp_path):
    opt = PointFusionOptions(min_consistent=1, num_neighbors=5)
    clean = fuse_points(_views(room, tmp_path / "a"), tmp_path / "clean.ply", opt, **QUIET)
    P, C = read_points_ply(tmp_path / "clean.ply")
    assert len(P) == clean.count > 0.25 * 6 * room.config.width * room.config.height
    assert C is not None and C.shape == P.shape
    assert np.percentile(_dist_to_gt(room, P), 99) < 0.01

    # one view 30 % off: inconsistent with every other view, so its points go and it supports nobody
    views = _views(room, tmp_path / "b", depth_fn=lambda i, d: d * 1.3 if i == 2 else d)
    bad = fuse_points(views, tmp_path / "bad.ply", opt, **QUIET)
    P, _ = read_points_ply(tmp_path / "bad.ply")
    assert np.percentile(_dist_to_gt(room, P), 99) < 0.01  # only consistent (exact) points survive
    assert bad.count < clean.count
    strict = fuse_points(views, tmp_path / "strict.ply", PointFusionOptions(min_consistent=2, num_neighbors=5),
                         **QUIET)
    assert strict.count < bad.count


def test_ply_writers_are_atomic(tmp_path):
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    write_mesh_ply(tmp_path / "m.ply", V, [[0, 1, 2]], colors=np.ones((3, 3)) * 0.5)
    V2, F2, C2 = read_mesh_ply(tmp_path / "m.ply")
    assert np.allclose(V2, V) and F2.tolist() == [[0, 1, 2]] and np.allclose(C2, 128 / 255, atol=1e-3)
    with pytest.raises(RuntimeError):
        with PointStreamWriter(tmp_path / "p.ply") as w:
            w.add(V, np.zeros((3, 3)))
            raise RuntimeError("interrupted")
    assert not (tmp_path / "p.ply").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["m.ply"]  # no temporary file left behind


def test_depth_reader_nan_and_corrupt(tmp_path):
    d = np.ones((4, 5), np.float32)
    d[0, 0] = np.nan
    d[1, 1] = -3
    np.save(tmp_path / "a.npy", d)
    msgs = []
    r = read_depth_file(tmp_path / "a.npy", msgs.append)
    assert r[0, 0] == 0 and r[1, 1] == 0 and r[2, 2] == 1
    assert len(msgs) == 1 and "a.npy" in msgs[0] and "NaN" in msgs[0]
    (tmp_path / "b.npy").write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(SceneError, match="b.npy"):
        read_depth_file(tmp_path / "b.npy")
    np.save(tmp_path / "c.npy", np.ones((2, 3, 4)))
    with pytest.raises(SceneError, match="c.npy.*2-D"):
        read_depth_file(tmp_path / "c.npy")


def test_bounds_are_robust():
    rng = np.random.default_rng(0)
    X = np.concatenate([rng.random((1000, 3)), [[1e6, 1e6, 1e6]]])
    b = scene_bounds(X)
    assert isinstance(b, Bounds) and b.diagonal < 3


def _sphere_views(folder, radius=0.5, distance=10.0, n=6, f=900.0, w=160, h=120):
    """Views on a ring ``distance`` from a sphere at the origin (an object much smaller than its cameras'
    distance, like Middlebury's temple), with the sphere's exact depth (ray-sphere, plain numpy; 0 = sky)."""
    folder.mkdir(parents=True, exist_ok=True)
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)  # COLMAP: pixel centres at +0.5
    rays = np.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, np.ones_like(u)], -1)
    out = []
    for i in range(n):
        a = 2 * np.pi * i / n
        c = distance * np.array([np.cos(a), 0.3, np.sin(a)])
        z = -c / np.linalg.norm(c)  # looking at the origin
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])  # world -> camera rows
        oc = R @ -c  # the sphere's centre in the camera frame
        # |t r - oc| = radius, depth = t (r has z = 1)
        A = (rays ** 2).sum(-1)
        B = -2 * rays @ oc
        disc = B ** 2 - 4 * A * (oc @ oc - radius ** 2)
        depth = np.where(disc > 0, (-B - np.sqrt(np.maximum(disc, 0))) / (2 * A), 0.0).astype(np.float32)
        p = folder / f"v{i}.npy"
        np.save(p, depth)
        out.append(FusionView(name=f"v{i}", width=w, height=h, K=K, cam_from_world=np.c_[R, -R @ c], depth_path=p))
    return out


def test_default_depth_cutoff_reaches_an_object_seen_from_afar(tmp_path, room):
    """The default cut-off is depth_max_factor x the larger of the diagonal and the farthest camera's distance to
    the far side of the scene: cameras 10 units from a unit-sized object keep its depth (a cut-off at the diagonal,
    1.8 units, cut every pixel), and a room's cut-off stays its diagonal."""
    views = _sphere_views(tmp_path / "sphere")
    b = Bounds(np.full(3, -0.52), np.full(3, 0.52))
    C = np.array([-v.cam_from_world[:, :3].T @ v.cam_from_world[:, 3] for v in views])
    diag = np.sqrt(3) * 1.04
    expected = max(diag, np.linalg.norm(C, axis=1).max() + diag / 2)  # the bounds' centre is the origin
    geom = resolve_geometry(views, b, TsdfOptions(uncertainty_weights=False))
    assert geom.depth_max == pytest.approx(expected) and expected > 10
    assert resolve_geometry(views, b, TsdfOptions(depth_max_factor=2.0)).depth_max == pytest.approx(2 * expected)
    assert resolve_geometry(views, b, TsdfOptions(depth_max=3.0)).depth_max == 3.0
    mesh = fuse_tsdf(views, b, TsdfOptions(uncertainty_weights=False), **QUIET)
    r = np.linalg.norm(mesh.vertices, axis=1)
    assert len(mesh.vertices) > 500 and np.median(np.abs(r - 0.5)) < geom.voxel_size, np.median(np.abs(r - 0.5))
    pts = fuse_points(views, tmp_path / "sphere.ply", PointFusionOptions(num_neighbors=2, min_consistent=1), bounds=b,
                      voxel_size=geom.voxel_size, **QUIET)
    assert pts.stats["depth_max"] == pytest.approx(expected) and pts.stats["points"] > 100
    # cameras inside the bounds (a room): the cut-off is the diagonal, as before
    rb = _bounds(room)
    rviews = _views(room, tmp_path / "room")
    rC = np.array([-v.cam_from_world[:, :3].T @ v.cam_from_world[:, 3] for v in rviews])
    assert np.all((rC > rb.lo) & (rC < rb.hi))
    assert resolve_geometry(rviews, rb, TsdfOptions()).depth_max == pytest.approx(np.linalg.norm(rb.hi - rb.lo))


@pytest.mark.slow
def test_bench_ply_runs(capsys):
    """scripts/bench_ply.py (the measurement behind keeping the streaming PLY writer) runs and prints its table."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("bench_ply", Path(__file__).resolve().parents[1] / "scripts" / "bench_ply.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--points", "2000", "--chunk", "500", "--faces", "1000", "--repeats", "1"]) == 0
    out = capsys.readouterr().out
    for v in mod.VARIANTS:
        assert f"| {v} |" in out
