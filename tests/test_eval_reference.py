"""The evaluation defaults follow the reference evaluation code (eval_protocols.md), checked against values
derived here from the protocol text with plain numpy / scipy / OpenCV / trimesh / Open3D, not with the
project's functions: back-face culling (ScanNet, pyrender), the orientation of murre's fused meshes, the
Replica box (trimesh's oriented_bounds), DTU point clouds (not culled) and masks (3-channel 8-bit),
duplicate vertices merged on load (trimesh.load), departures named in the output, units in every column.
"""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from murre.evaluation import EvaluationError, Geometry, save_geometry
from tests.helpers.benchmarks import box_room, grid_plane, look_at

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def compose(overrides):
    from hydra import compose as _compose
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return _compose("evaluate", overrides=overrides)


def _flip(g: Geometry) -> Geometry:
    return Geometry(g.vertices, g.faces[:, [0, 2, 1]].copy())


def _join(*gs: Geometry) -> Geometry:
    off = np.cumsum([0] + [len(g.vertices) for g in gs])
    return Geometry(np.concatenate([g.vertices for g in gs]), np.concatenate([g.faces + o for g, o in zip(gs, off)]))


# ----------------------------------------------------------------------------------------------------
# ScanNet: back faces (pyrender culls them), clipping planes, pixel centres


def test_render_depth_single_sided_panels_seen_from_behind():
    from murre.benchmarks.scannet import render_depth

    W, H = 64, 48
    K = np.array([[50.0, 0, 31.5], [0, 50, 23.5], [0, 0, 1]])
    c2w = look_at((0, 0, 3.0), (0, 0, 0), up=(0, 1, 0))  # looks down -z
    floor = grid_plane(-4, 4, -4, 4, 1.0, z=0.0)  # normal +z: faces the camera
    p1 = _flip(grid_plane(-0.5, 0.5, -0.5, 0.5, 0.5, z=1.0))  # normal -z: seen from behind
    p2 = _flip(grid_plane(-0.1, 0.1, -0.1, 0.1, 0.1, z=2.0))  # a second back face in front of the first
    assert np.cross(*(floor.vertices[floor.faces[0, 1:]] - floor.vertices[floor.faces[0, 0]]))[2] > 0
    scene = _join(floor, p1, p2)

    # expected: the rays of an OpenGL window (pixel u -> x/z = (u + 0.5 - cx) / fx), intersected by hand
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    d_w = d_cam @ c2w[:3, :3].T  # world direction per unit z-depth (camera z = -world z here)

    def on(half, zw):  # the ray meets the square |x|, |y| <= half at world height zw, at z-depth 3 - zw
        t = 3.0 - zw
        x, y = t * d_w[..., 0], t * d_w[..., 1]
        return (np.abs(x) <= half) & (np.abs(y) <= half)

    in1, in2 = on(0.5, 1.0), on(0.1, 2.0)
    assert in2.any() and (in1 & ~in2).any() and (~in1).any()
    seen_all = np.where(in2, 1.0, np.where(in1, 2.0, 3.0))
    np.testing.assert_allclose(render_depth(scene, K, c2w, W, H, pixel_offset=0.5), seen_all, atol=1e-4)
    stats: dict = {}
    culled = render_depth(scene, K, c2w, W, H, cull_backfaces=True, pixel_offset=0.5, stats=stats)
    np.testing.assert_allclose(culled, 3.0, atol=1e-4)  # through both back faces, onto the floor
    assert stats["rays_hit"] == W * H and stats["backface_first_hits"] == int(in1.sum())
    # pyrender's near plane: hits nearer than znear are clipped, the ray goes on
    np.testing.assert_allclose(render_depth(scene, K, c2w, W, H, pixel_offset=0.5, znear=1.5),
                               np.where(in1, 2.0, 3.0), atol=1e-4)
    np.testing.assert_allclose(render_depth(scene, K, c2w, W, H, pixel_offset=0.5, zfar=2.5),
                               np.where(in2, 1.0, np.where(in1, 2.0, 0.0)), atol=1e-4)


def _legacy_uniform_vertices(frames, K, W, H, voxel, trunc, lo, res):
    """Open3D's own legacy UniformTSDFVolume (same integration code as the references' ScalableTSDFVolume,
    which integrates nothing in the pinned Open3D), origin on the voxel grid ``lo * voxel``."""
    import open3d as o3d

    vol = o3d.pipelines.integration.UniformTSDFVolume(length=res * voxel, resolution=res, sdf_trunc=trunc,
                                                      color_type=o3d.pipelines.integration.TSDFVolumeColorType.NoColor,
                                                      origin=np.asarray(lo, np.float64) * voxel)
    intr = o3d.camera.PinholeCameraIntrinsic(W, H, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    for d, c2w in frames:
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.zeros((H, W, 3), np.uint8)), o3d.geometry.Image(np.asarray(d, np.float32)),
            depth_scale=1.0, depth_trunc=5.0, convert_rgb_to_intensity=False)
        vol.integrate(rgbd, intr, np.linalg.inv(c2w))
    return np.asarray(vol.extract_triangle_mesh().vertices)


def _nearest(a, b):
    return cKDTree(b).query(a)[0]


def test_refusion_matches_the_legacy_tsdf_volume_on_a_slanted_plane():
    """The references fuse pyrender depth (rays through u + 0.5) in Open3D's legacy volume (voxel depth from
    pixel int(u + 0.5), voxel centres at (i + 1/2) voxel, SDF along the ray): on a slanted plane that pairing
    shifts the fused surface by a known amount.  Open3D's legacy UniformTSDFVolume fed depth computed here by
    ray-plane intersection is the yardstick."""
    from murre.benchmarks.scannet import fuse_depth_maps, refuse

    # f = 50.37, not 50: at 50, whole columns of voxel centres (x / z = -0.2) project exactly onto a pixel border
    # (u + 0.5 = 22.000), where float rounding, not the convention, picks the pixel
    W, H, f, cx, cy = 64, 48, 50.37, 31.5, 23.5
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]])
    n, c = np.array([0.6, 0.0, -0.8]), -1.6  # the plane n . X = c, i.e. z = 2 + 0.75 x (camera at the origin)
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = np.stack([(u - cx) / f, (v - cy) / f, np.ones_like(u)], -1)
    depth = (c / (rays @ n)).astype(np.float32)
    vox, trunc = 0.02, 0.06
    legacy = _legacy_uniform_vertices([(depth, np.eye(4))], K, W, H, vox, trunc, lo=(-100, -100, 25), res=200)
    a, b, p0 = np.array([0.8, 0, 0.6]), np.array([0, 1.0, 0]), n * c
    corners = np.array([p0 + 5 * (s * a + t * b) for s, t in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    if np.cross(corners[1] - corners[0], corners[2] - corners[0]) @ (-p0) < 0:
        faces = faces[:, [0, 2, 1]]  # towards the camera
    ours = refuse(Geometry(corners, faces), [np.eye(4)], K, W, H, voxel=vox, sdf_trunc=trunc, depth_trunc=5.0).vertices

    def offset(X):  # mean signed distance to the plane, inside the image's interior
        X = X[(np.abs(X[:, 1]) < 0.5) & (np.abs(X[:, 0]) < 0.8)]
        assert len(X) > 3000
        return float(np.mean(X @ n - c))

    ref = offset(legacy)
    assert abs(ref) > 0.25 * vox  # the half-pixel pairing is visible at this slant
    assert offset(ours) == pytest.approx(ref, rel=0.02)  # (over its own vertices, a subset of the legacy's)
    # the fusion alone, fed the same depth: the legacy UniformTSDFVolume integrates every voxel of its 4 m cube,
    # the scalable one (the re-fusion's) only the touched units; inside the cube, the re-fusion's vertices are a
    # subset of the legacy ones, up to float rounding
    fused = fuse_depth_maps([(depth, np.eye(4))], K, vox, trunc, 5.0).vertices
    inside = np.all((fused > np.array([-2.0, -2.0, 0.5]) + 2 * vox) & (fused < np.array([2.0, 2.0, 4.5]) - 2 * vox), 1)
    assert inside.sum() > 0.9 * len(legacy)
    assert _nearest(fused[inside], legacy).max() < 1e-3 * vox


def _box_on_floor_depth(K, c2w, W, H, lo, hi):
    """z-depth of an axis-aligned box standing on the floor z = 0, by ray-slab intersection, through the
    pixel centres of an OpenGL window (u + 0.5), as pyrender renders."""
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3) @ c2w[:3, :3].T
    o = c2w[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (np.asarray(lo) - o) / d, (np.asarray(hi) - o) / d
        t_in, t_out = np.nanmax(np.minimum(t1, t2), 1), np.nanmin(np.maximum(t1, t2), 1)
        t_box = np.where((t_in <= t_out) & (t_in > 0), t_in, np.inf)
        t_floor = np.where(d[:, 2] < 0, -o[2] / d[:, 2], np.inf)
    t = np.minimum(t_box, t_floor)  # camera z component of d is 1: t is the z-depth
    return np.where(np.isfinite(t), t, 0.0).reshape(H, W).astype(np.float32)


def test_refusion_grid_is_the_legacy_scalable_volume_at_grazing_views():
    """The top of a low box seen from the side (cameras 4-6 cm above it): which voxels are observed, and so
    which cubes become surface, depends on where the voxel centres are ((i + 1/2) voxel in the legacy volume,
    not i voxel), on which units a depth map touches and on the SDF (along the ray).  Expected: the plain-numpy
    legacy volume of tests/helpers/legacy_tsdf.py (checked against Open3D's own UniformTSDFVolume here);
    the re-fusion must give the same vertices, up to float rounding."""
    from murre.benchmarks.scannet import fuse_depth_maps
    from tests.helpers import legacy_tsdf

    W, H = 96, 72
    K = np.array([[80.0, 0, 47.5], [0, 80, 35.5], [0, 0, 1]])
    lo, hi = (-0.5, -0.4, -0.01), (0.5, 0.4, 0.3)
    frames = []
    for i, a in enumerate(np.deg2rad(np.arange(0, 360, 30) + 7)):
        r = 1.8 + 0.2 * (i % 3)
        eye = np.array([r * np.cos(a), r * np.sin(a), 0.34 + 0.02 * (i % 2)])
        c2w = look_at(eye, np.array([0.1 * np.sin(a), 0.0, 0.25]))
        frames.append((_box_on_floor_depth(K, c2w, W, H, lo, hi), c2w))
    vox, trunc = 0.04, 0.12
    # the yardstick is the legacy volume: with every voxel of a box integrated, it is Open3D's UniformTSDFVolume
    box_lo, res = np.array([-24, -24, -8]), 48
    o3d_v = _legacy_uniform_vertices(frames, K, W, H, vox, trunc, box_lo, res)
    np_v = legacy_tsdf.vertices(legacy_tsdf.integrate(frames, K, vox, trunc, 5.0, box=(box_lo, box_lo + res)))
    assert len(np_v) == len(o3d_v) > 2000
    assert _nearest(np_v, o3d_v).max() < 1e-3 * vox and _nearest(o3d_v, np_v).max() < 1e-3 * vox
    # the scalable volume: only the touched units
    expect = legacy_tsdf.vertices(legacy_tsdf.integrate(frames, K, vox, trunc, 5.0))
    ours = fuse_depth_maps(frames, K, vox, trunc, 5.0).vertices
    assert len(ours) == len(expect) > 5000
    assert _nearest(ours, expect).max() < 1e-3 * vox and _nearest(expect, ours).max() < 1e-3 * vox
    # the scene tells the conventions apart: the z-difference SDF (the tensor grid's) leaves other vertices
    zdiff = legacy_tsdf.vertices(legacy_tsdf.integrate(frames, K, vox, trunc, 5.0, along_ray=False))
    assert abs(len(zdiff) - len(expect)) > 0.01 * len(expect)


@pytest.fixture(scope="module")
def scannet_room(tmp_path_factory):
    from tests.helpers.benchmarks import write_scannet_fixture

    root = tmp_path_factory.mktemp("scannet_ref")
    info = write_scannet_fixture(root / "scannet", scene="0050_00", write_images=False)
    lo, hi = np.array(info["lo"]), np.array(info["hi"])
    room = box_room(lo + 0.01, hi - 0.01, 0.05)  # faces the cameras inside
    # a panel 0.5 m in front of the +x wall, facing the wall: every camera (x <= 3) sees its back
    panel = grid_plane(0.5, 2.5, 0.5, 2.0, 0.05, z=0.0)
    Vp = panel.vertices[:, [2, 0, 1]] + [3.5, 0.0, 0.0]  # (x, y, z) <- (3.5, u, v): normal +x
    panel = Geometry(Vp, panel.faces)
    assert np.cross(*(Vp[panel.faces[0, 1:]] - Vp[panel.faces[0, 0]]))[0] > 0
    T = info["to_normalized"]
    for name, g in (("room", room), ("room_panel", _join(room, panel)), ("room_inverted", _flip(room))):
        save_geometry(root / name / "0050_00" / "mesh.ply", g.transformed(T))
    return root


_SCANNET_RUNS: dict = {}


def _scannet(root, pred, *extra):
    from murre.benchmarks.harness import evaluate

    key = (str(root), pred, extra)
    if key in _SCANNET_RUNS:
        return _SCANNET_RUNS[key]
    cfg = compose(["benchmark=scannet", f"data_root={root}/scannet", f"pred_root={root}/{pred}", "scenes=[0050_00]",
                   f"out_dir={root}/out_{pred}_{len(extra)}", "scene_root=unused", "plots=false", *extra])
    _SCANNET_RUNS[key] = evaluate(cfg, verbose=False)
    return _SCANNET_RUNS[key]


def test_scannet_back_faces_culled_by_default(scannet_room):
    ref = _scannet(scannet_room, "room")
    m_ref = ref["scenes"][0]["metrics"]
    assert ref["departures"] == [] and m_ref["fscore"] > 0.97
    assert m_ref["backface_first_hit_fraction"] == 0.0
    # a back-facing panel is invisible to the reference renderer: the same re-fused mesh, the same score
    m = _scannet(scannet_room, "room_panel")["scenes"][0]["metrics"]
    for k in ("num_pred", "num_gt"):
        assert m[k] == m_ref[k]
    for k in ("accuracy", "completeness", "precision", "recall", "fscore"):
        assert m[k] == pytest.approx(m_ref[k], abs=1e-6), k
    assert 0 < m["backface_first_hit_fraction"] < 0.5
    # rendering back faces (a departure, named) puts the panel into the re-fused mesh, 0.5 m off the wall
    r = _scannet(scannet_room, "room_panel", "benchmark.protocol.cull_backfaces=false")
    m_nc = r["scenes"][0]["metrics"]
    assert m_nc["precision"] < m_ref["precision"] - 0.05 and m_nc["fscore"] < m_ref["fscore"] - 0.03
    assert [d["key"] for d in r["departures"]] == ["benchmark.protocol.cull_backfaces"]
    text = (scannet_room / "out_room_panel_1" / "scannet.md").read_text()
    assert "Departures from the reference" in text and "cull_backfaces" in text


def test_scannet_inverted_winding_is_reported_and_can_be_flipped(scannet_room):
    r = _scannet(scannet_room, "room_inverted")
    row = r["scenes"][0]
    assert row["metrics"]["fscore"] == 0.0 and row["metrics"]["backface_first_hit_fraction"] == 1.0
    assert any("flip_faces" in w for w in row["warnings"])
    assert "flip_faces" in (scannet_room / "out_room_inverted_0" / "scannet.md").read_text()
    m_ref = _scannet(scannet_room, "room")["scenes"][0]["metrics"]
    r2 = _scannet(scannet_room, "room_inverted", "benchmark.protocol.flip_faces=true")
    assert r2["scenes"][0]["metrics"]["fscore"] == pytest.approx(m_ref["fscore"], abs=1e-6)
    assert [d["key"] for d in r2["departures"]] == ["benchmark.protocol.flip_faces"]


def test_fused_tsdf_mesh_faces_the_cameras(tmp_path):
    """Back-face culling (the ScanNet default) needs murre's fused meshes to face the cameras: the faces a
    camera sees first along its rays have normals (right-hand rule) pointing back towards it."""
    import open3d as o3d

    from murre.fusion import FusionView, TsdfOptions, fuse_tsdf, scene_bounds
    from murre.scene.synthetic import SyntheticSceneConfig, generate_scene

    syn = generate_scene(tmp_path / "scene",
                         SyntheticSceneConfig(seed=3, kind="room", num_views=6, width=96, height=72))
    views = []
    for v in syn.views:
        p = tmp_path / f"{v.name}.npy"
        np.save(p, syn.load_depth(v.name).astype(np.float32))
        views.append(FusionView(name=v.name, width=v.width, height=v.height, K=v.K, cam_from_world=v.cam_from_world,
                                depth_path=p))
    gt = np.asarray(o3d.io.read_triangle_mesh(str(syn.mesh_path)).vertices)
    fused = fuse_tsdf(views, scene_bounds(gt, percentile=0.0, margin=0.02),
                      TsdfOptions(voxel_size=0.05, weight_threshold=0.5, uncertainty_weights=False),
                      log=lambda s: None, progress=False)
    V, F = fused.vertices.astype(np.float64), fused.triangles.astype(np.int64)
    assert len(F) > 1000
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(V.astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(F.astype(np.int32))
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(mesh)
    for v in syn.views:
        R, t = v.cam_from_world[:, :3], v.cam_from_world[:, 3]
        u, w = np.meshgrid(np.arange(v.width) + 0.5, np.arange(v.height) + 0.5)  # COLMAP K: centres at +0.5
        d = np.stack([(u - v.K[0, 2]) / v.K[0, 0], (w - v.K[1, 2]) / v.K[1, 1], np.ones_like(u)], -1).reshape(-1, 3) @ R
        o = np.broadcast_to(-R.T @ t, d.shape)
        ans = rc.cast_rays(o3d.core.Tensor(np.concatenate([o, d], 1).astype(np.float32)))
        hit = np.isfinite(ans["t_hit"].numpy())
        prim = ans["primitive_ids"].numpy()[hit].astype(np.int64)
        facing = np.einsum("ij,ij->i", fn[prim], d[hit]) < 0
        assert hit.mean() > 0.9 and facing.mean() > 0.99, (v.name, hit.mean(), facing.mean())


# ----------------------------------------------------------------------------------------------------
# Replica: the GT box is trimesh's oriented_bounds


def test_replica_box_is_trimesh_oriented_bounds():
    import trimesh

    from murre.benchmarks.replica import obb_crop, oriented_box

    rng = np.random.default_rng(7)
    for trial in range(3):
        room = box_room((0, 0, 0), rng.uniform(2, 6, 3), 0.25)
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        Rm = trimesh.transformations.quaternion_matrix(q)[:3, :3]
        gt = (room.vertices + rng.normal(0, 0.03, room.vertices.shape)) @ Rm.T + rng.uniform(-5, 5, 3)
        T_ref, ext = trimesh.bounds.oriented_bounds(trimesh.Trimesh(gt, room.faces, process=False))
        np.testing.assert_allclose(oriented_box(gt), T_ref, atol=1e-12)
        # the crop: the reconstruction's vertices strictly inside the GT's box enlarged 5 % about its centre
        rec = Geometry(gt + rng.normal(0, 0.15, gt.shape), room.faces)
        g = gt @ T_ref[:3, :3].T + T_ref[:3, 3]
        r = rec.vertices @ T_ref[:3, :3].T + T_ref[:3, 3]
        inside = np.all((r > g.min(0) * 1.05) & (r < g.max(0) * 1.05), axis=1)
        assert 0 < inside.sum() < len(r)
        kept = obb_crop(rec, gt, 1.05)
        np.testing.assert_array_equal(kept.faces, room.faces[inside[room.faces].all(1)])
    assert compose(["benchmark=replica", "data_root=/d"]).benchmark.protocol.obb_method == "trimesh"
    with pytest.raises(EvaluationError, match="obb_method"):
        oriented_box(gt, "minimal_jylanki")  # removed: not the reference, and not needed
    with pytest.raises(EvaluationError, match="empty"):
        oriented_box(np.zeros((10, 3)), "aabb")


# ----------------------------------------------------------------------------------------------------
# DTU: point clouds are not culled by default; masks are read as 3-channel 8-bit; meshes merged on load


@pytest.fixture(scope="module")
def dtu(tmp_path_factory):
    from tests.helpers.benchmarks import write_dtu_fixture

    root = tmp_path_factory.mktemp("dtu_ref")
    info = write_dtu_fixture(root / "DTU", scan=24, write_images=False)
    patch = grid_plane(-10, 10, -10, 10, 0.5, z=1.0).vertices  # 1 mm above the GT patch, on its xy grid
    floater = grid_plane(16, 18, -1, 1, 0.5, z=0.0).vertices  # beside the patch: outside every (dilated) mask
    pts = np.concatenate([patch, floater])
    save_geometry(root / "preds" / "scan24" / "murre" / "points.ply",
                  Geometry(pts @ np.linalg.inv(info["scale_mat"])[:3, :3].T, None))  # normalised frame
    return root, info, patch, floater


def _dtu(root, *extra):
    from murre.benchmarks.harness import evaluate

    cfg = compose(["benchmark=dtu", f"data_root={root}/DTU", f"scene_root={root}/preds", "scenes=[scan24]",
                   f"out_dir={root}/out{len(extra)}", "plots=false", *extra])
    return evaluate(cfg, verbose=False)


def test_dtu_points_not_culled_by_default(dtu):
    root, info, patch, floater = dtu
    gt = info["gt_points"]
    # the reference's pcd mode, by hand: points >= 0.5 mm apart survive the 0.2 mm down-sampling, all lie in
    # the bounding box and the (all-true) observation mask; distances >= 20 mm would be dropped (none here)
    d_patch = cKDTree(gt).query(patch)[0]
    d_float = cKDTree(gt).query(floater)[0]
    np.testing.assert_allclose(d_patch, 1.0)
    np.testing.assert_allclose(d_float, floater[:, 0] - 10.0, atol=1e-9)
    acc_all = np.concatenate([d_patch, d_float]).mean()
    comp = cKDTree(np.concatenate([patch, floater])).query(gt)[0].mean()
    r = _dtu(root)
    m = r["scenes"][0]["metrics"]
    assert m["culled"] is False and r["departures"] == []
    assert m["accuracy"] == pytest.approx(acc_all, abs=1e-9) and m["completeness"] == pytest.approx(comp, abs=1e-9)
    assert "no departures" in (root / "out0" / "dtu.md").read_text()

    # culling the points by the masks is an option: the floaters go, and the output names the departure
    rc = _dtu(root, "benchmark.protocol.cull=true")
    mc = rc["scenes"][0]["metrics"]
    assert mc["culled"] is True and mc["num_culled_vertices"] == len(patch)
    assert mc["accuracy"] == pytest.approx(1.0, abs=1e-9) and mc["completeness"] == pytest.approx(comp, abs=1e-9)
    assert mc["chamfer"] < m["chamfer"]
    assert len(rc["departures"]) == 1 and "point cloud culled" in rc["departures"][0]["what"]
    assert "point cloud culled" in (root / "out1" / "dtu.md").read_text()
    rows = list(csv.reader((root / "out1" / "dtu.csv").open()))
    assert rows[0][-1] == "protocol" and all("point cloud culled" in row[-1] for row in rows[1:])
    # why, by hand: in every view every point falls inside the image; the patch points lie on or inside the
    # mask's outline (the projected patch), the floaters more than the 12-px dilation outside it
    from matplotlib.path import Path as Polygon

    W, H = info["size"]
    corners = np.array([[-10, -10, 0], [10, -10, 0], [10, 10, 0], [-10, 10, 0.0]])
    for c2w in info["c2w"]:
        w2c = np.linalg.inv(c2w)

        def project(X):
            pc = X @ w2c[:3, :3].T + w2c[:3, 3]
            return pc[:, :2] / pc[:, 2:] * info["K"][0, 0] + info["K"][:2, 2]

        outline = project(corners)
        a, b = outline, np.roll(outline, -1, 0)
        for P, inside in ((patch, True), (floater, False)):
            uv = project(P)
            assert np.all((uv > 0) & (uv < [W - 1, H - 1]))
            t = np.clip(np.einsum("nij,ij->ni", uv[:, None] - a, b - a) / np.sum((b - a) ** 2, 1), 0, 1)
            edge = np.linalg.norm(uv[:, None] - (a + t[..., None] * (b - a)), axis=2).min(1)
            within = Polygon(outline).contains_points(uv) | (edge < 5.0)  # the patch is 1 mm above z = 0
            if inside:
                assert within.all()
            else:
                assert not within.any() and edge.min() > 12 + 2


def test_dtu_mask_read_as_3_channel_8_bit(tmp_path):
    import cv2

    from murre.benchmarks.dtu import load_dtu_masks, read_dtu_mask

    m16 = np.zeros((20, 30), np.uint16)
    m16[2:6, 2:6] = 100  # 8-bit: round(100 / 256) = 0 -> background (IMREAD_UNCHANGED would say foreground)
    m16[10:14, 2:6] = 1000  # 8-bit: 4 -> foreground
    m16[10:14, 20:24] = 65535
    cv2.imwrite(str(tmp_path / "m16.png"), m16)
    assert cv2.imread(str(tmp_path / "m16.png"), cv2.IMREAD_UNCHANGED).dtype == np.uint16
    expect = np.rint(m16.astype(np.float64) / 256.0) > 0  # OpenCV's 16 -> 8 bit conversion: v / 256, rounded
    np.testing.assert_array_equal(read_dtu_mask(tmp_path / "m16.png"), expect)
    assert not read_dtu_mask(tmp_path / "m16.png")[2:6, 2:6].any()
    # colour masks: channel 0 of OpenCV's BGR image, i.e. blue; red alone is background
    bgr = np.zeros((20, 30, 3), np.uint8)
    bgr[0:5, 0:5, 2] = 255  # red
    bgr[5:10, 5:10, 0] = 7  # blue
    cv2.imwrite(str(tmp_path / "c.png"), bgr)
    got = read_dtu_mask(tmp_path / "c.png")
    assert got.sum() == 25 and got[5:10, 5:10].all()
    (tmp_path / "masks").mkdir()
    cv2.imwrite(str(tmp_path / "masks" / "000.png"), m16)
    dil = load_dtu_masks(tmp_path / "masks", dilation=1)[0]
    assert dil[9, 3] and not dil[1, 3]  # the foreground square grows by one pixel, the 100-valued one is not there


def test_duplicate_vertices_merged_on_load(tmp_path):
    import open3d as o3d

    from murre.evaluation import load_geometry

    plane = grid_plane(0, 3, 0, 2, 1.0)
    soup_v = plane.vertices[plane.faces.ravel()]  # every triangle with its own three vertices
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    V = np.concatenate([soup_v, [[9.0, 9.0, 9.0]]])  # plus one vertex no face uses
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(soup_f.astype(np.int32)))
    o3d.io.write_triangle_mesh(str(tmp_path / "soup.ply"), m)
    raw = load_geometry(tmp_path / "soup.ply")
    assert len(raw.vertices) == len(V)
    merged = load_geometry(tmp_path / "soup.ply", merge_vertices=True)
    uniq, first = np.unique(soup_v, axis=0, return_index=True)
    assert len(merged.vertices) == len(uniq) == len(plane.vertices)
    np.testing.assert_array_equal(merged.vertices, soup_v[np.sort(first)])  # first-occurrence order
    np.testing.assert_array_equal(merged.vertices[merged.faces], soup_v[soup_f])  # the same triangles


def test_dtu_mesh_loaded_as_the_reference_loads_it(dtu, tmp_path):
    """MonoSDF's cull step reads the mesh with trimesh.load: duplicate vertices merge, unused ones go.  A mesh
    with a duplicated (re-pointed) vertex and a stray unused vertex inside the masks scores exactly as the
    clean mesh."""
    root, info, _, _ = dtu
    from murre.benchmarks.dtu import evaluate_dtu_scene

    clean = grid_plane(-10, 10, -10, 10, 1.0, z=1.0)
    V = np.concatenate([clean.vertices, clean.vertices[[5]], [[0.0, 0.0, 8.0]]])
    F = clean.faces.copy()
    users = np.nonzero((F == 5).any(1))[0]
    assert len(users) >= 2
    F[users[0]][F[users[0]] == 5] = len(clean.vertices)  # one face uses the copy, the others the original
    save_geometry(tmp_path / "clean.ply", clean)
    save_geometry(tmp_path / "dirty.ply", Geometry(V, F))
    kw = dict(scan_dir=root / "DTU" / "scan24", gt_root=root / "DTU" / "Offical_DTU_Dataset", scan=24,
              mesh_space="world")
    a = evaluate_dtu_scene(tmp_path / "clean.ply", **kw)
    b = evaluate_dtu_scene(tmp_path / "dirty.ply", **kw)
    assert b["num_removed_by_merge"] == 1 + 1 and a["num_removed_by_merge"] == 0 and a["culled"] and b["culled"]
    for k in ("accuracy", "completeness", "chamfer", "num_points", "num_downsampled"):
        assert a[k] == b[k], k


# ----------------------------------------------------------------------------------------------------
# configs and tables


@pytest.mark.parametrize("name", ["dtu", "replica", "scannet", "waymo"])
def test_defaults_are_the_reference_and_departures_are_named(name):
    from murre.benchmarks.base import config_get as _get
    from murre.benchmarks.harness import config_departures, to_plain

    cfg = compose([f"benchmark={name}", "data_root=/d", "scene_root=s", "out_dir=o"])
    plain = to_plain(cfg)
    ref = plain["benchmark"]["reference"]
    assert ref and config_departures(plain) == []
    for key, value in ref.items():
        assert _get(plain, key, "missing") != "missing", key
    key, value = next(iter(ref.items()))
    other = (not value) if isinstance(value, bool) else ([*value[:-1], value[-1] + 1] if isinstance(value, list)
                                                        else (1 if value is None else value * 2))
    plain2 = to_plain(compose([f"benchmark={name}", "data_root=/d", "scene_root=s", "out_dir=o",
                               f"{key}={other}".replace("True", "true").replace("False", "false")]))
    deps = config_departures(plain2)
    assert [d["key"] for d in deps] == [key] and deps[0]["scenes"] is None


def test_every_table_column_names_its_unit():
    from murre.benchmarks.tables import OUR_COLUMNS, benchmark_table

    units = {"dtu": "mm", "replica": "fraction", "scannet": "fraction", "waymo": "m"}
    for bench, cols in OUR_COLUMNS.items():
        metric = {"dtu": "chamfer", "replica": "fscore", "scannet": "fscore", "waymo": "rmse"}[bench]
        ones = {c[1]: 1.0 for c in cols}
        result = {"benchmark": bench, "metric": metric, "unit": units[bench], "paper_columns": ["Murre"],
                  "scenes": [{"label": "a", "status": "ok", "metrics": ones, "paper": {"Murre": 1}}],
                  "average": {"label": "Average", "metrics": ones, "paper": {"Murre": 1}}, "departures": []}
        header, _, raw = benchmark_table(result)
        assert header[0] == "Scene" and header[-1] == "protocol" and raw[0][-1] == "reference"
        for h in header[1:-1]:
            assert h.endswith(")") and "(" in h, (bench, h)
        assert f"paper Murre ({units[bench]})" in header and f"ours - paper Murre ({units[bench]})" in header
    h = benchmark_table({**result, "benchmark": "dtu", "metric": "chamfer", "unit": "mm"})[0]
    assert {"Acc (mm)", "Comp (mm)", "Chamfer (mm)"} <= set(h)
