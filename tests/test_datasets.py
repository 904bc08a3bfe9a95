"""Training data: EXR codec, the shared sample transform, readers on fixtures written in each dataset's
published layout (built from a synthetic scene, so geometry can be checked against its ground truth),
mixed batch sampling, split files and the preparation script."""
import csv
import json
import os

import numpy as np
import pytest
import torch

from murre.datasets.augmentation import AugmentationConfig, drop_points, hflip
from murre.datasets.base import FrameDataset, SampleError, fit_geometry, make_sample
from murre.datasets.exr import ExrError, read_exr, read_exr_channel
from murre.datasets.sampler import MixtureBatchSampler, MixtureDataset
from murre.depth.conditioning import build_conditioning
from murre.depth.sparse import ViewPoints
from tests.helpers.exr import write_exr

torch.set_num_threads(1)


# ----------------------------------------------------------------------------------------------
# fixtures
# ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def synth_scene(tmp_path_factory):
    """A small object scene rendered by murre.scene.synthetic (GT cameras, planar depth, images)."""
    from murre.scene.synthetic import SyntheticSceneConfig, generate_scene

    root = tmp_path_factory.mktemp("synth") / "scene"
    return generate_scene(root, SyntheticSceneConfig(seed=7, kind="object", num_views=6, width=160, height=120, arc_deg=100.0,
                                                     write_known_cameras=True))


def _plane_frame(H=60, W=80, n=200, seed=0):
    """Image, depth = 2 + x/W (planar ramp) and points sampled on it (z = the depth at the point)."""
    rng = np.random.default_rng(seed)
    xs = np.arange(W) + 0.5
    depth = np.repeat((2.0 + xs / W)[None, :], H, 0).astype(np.float32)
    image = rng.random((H, W, 3)).astype(np.float32)
    u = rng.uniform(0, W, n)
    v = rng.uniform(0, H, n)
    z = 2.0 + np.floor(u) / W + 0.5 / W
    pts = ViewPoints("f", W, H, u, v, z, np.zeros(n), np.full(n, 3))
    return image, depth, pts


# ----------------------------------------------------------------------------------------------
# EXR
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("comp", ["NONE", "RLE", "ZIPS", "ZIP", "PIZ"])
@pytest.mark.parametrize("ptype", ["FLOAT", "HALF"])
def test_exr_round_trip(tmp_path, comp, ptype):
    """A file written by the OpenEXR library (depth as Z / Y, half or float) reads back with its values and
    stored type; the depth reader picks Z and returns float32."""
    rng = np.random.default_rng(0)
    a = (rng.random((21, 17)) * 50).astype(np.float32)
    a[3:7] = 2.5  # runs, for RLE
    path = write_exr(tmp_path / "d.exr", {"Y": a, "Z": a * 2}, compression=comp, pixel_type=ptype)
    ch = read_exr(path)
    ref = a.astype(np.float16).astype(np.float32) if ptype == "HALF" else a
    assert sorted(ch) == ["Y", "Z"]
    assert ch["Y"].dtype == (np.float16 if ptype == "HALF" else np.float32) and ch["Y"].shape == (21, 17)
    np.testing.assert_array_equal(ch["Y"].astype(np.float32), ref)
    d = read_exr_channel(path)
    assert d.dtype == np.float32
    np.testing.assert_array_equal(d, (2 * ref if ptype == "FLOAT" else (a * 2).astype(np.float16).astype(np.float32)))


def test_exr_rgb_channels_stay_separate(tmp_path):
    """An RGB(+Z) file: R, G, B come back as separate (H, W) channels; depth is Z, else R."""
    rng = np.random.default_rng(1)
    rgb = rng.random((3, 6, 5)).astype(np.float32)
    z = rng.random((6, 5)).astype(np.float32) + 1
    p = write_exr(tmp_path / "rgbz.exr", {"R": rgb[0], "G": rgb[1], "B": rgb[2], "Z": z}, pixel_type="HALF")
    ch = read_exr(p)
    assert sorted(ch) == ["B", "G", "R", "Z"]
    for i, c in enumerate("RGB"):
        np.testing.assert_array_equal(ch[c], rgb[i].astype(np.float16))
    np.testing.assert_array_equal(read_exr_channel(p), z.astype(np.float16).astype(np.float32))
    q = write_exr(tmp_path / "rgb.exr", {"R": rgb[0], "G": rgb[1], "B": rgb[2]})
    np.testing.assert_array_equal(read_exr_channel(q), rgb[0])
    np.testing.assert_array_equal(read_exr_channel(q, "G"), rgb[1])
    with pytest.raises(ExrError, match="no channel 'Q'"):
        read_exr_channel(q, "Q")
    two = write_exr(tmp_path / "two.exr", {"a": z, "b": z})
    with pytest.raises(ExrError, match="cannot tell which channel is depth"):
        read_exr_channel(two)


def test_exr_errors(tmp_path):
    p = tmp_path / "x.exr"
    p.write_bytes(b"not an exr file")
    with pytest.raises(ExrError, match=r"x\.exr: cannot read EXR"):
        read_exr(p)
    with pytest.raises(ExrError, match="file not found"):
        read_exr(tmp_path / "missing.exr")
    write_exr(p, np.ones((40, 30), np.float32), compression="NONE")
    raw = p.read_bytes()
    p.write_bytes(raw[: len(raw) // 2])  # truncated
    with pytest.raises(ExrError, match=r"x\.exr"):
        read_exr(p)


# ----------------------------------------------------------------------------------------------
# the sample transform
# ----------------------------------------------------------------------------------------------

def test_fit_geometry_paper_sizes():
    assert fit_geometry(768, 1024, 384, 512) == (384, 512, 0, 0)  # Hypersim: pure 0.5 scale
    assert fit_geometry(512, 512, 384, 512) == (512, 512, 0, 64)  # 3D Ken Burns: centre crop of the height


@pytest.mark.parametrize("flip", [0.0, 1.0])
def test_sample_geometry_keeps_points_on_depth(flip):
    image, depth, pts = _plane_frame(H=64, W=96)
    aug = AugmentationConfig(hflip=flip, point_dropout=0.0)
    s = make_sample(image, depth, pts, (32, 40), np.random.default_rng(1), aug, {"knn_k": 3})
    sp, gt = s["sparse_depth"][0], s["gt_depth"][0]
    m = sp > 0
    assert m.sum() > 50
    # every rasterised point lies on the GT depth at its pixel after scale + crop (+ flip)
    np.testing.assert_allclose(sp[m], gt[m], rtol=0.03)
    # flip: depth increases to the left instead of the right
    assert (gt[:, -1].mean() > gt[:, 0].mean()) == (flip == 0.0)


def test_sample_normalisation_uses_the_sfm_range_and_inference_conditioning():
    image, depth, pts = _plane_frame()
    s = make_sample(image, depth, pts, (60, 80), None, None, {"knn_k": 3, "use_distance": True})
    sp = s["sparse_depth"][0]
    ref = build_conditioning(sp, sp > 0, knn_k=3, use_distance=True)
    assert np.isclose(s["d_min"], ref.normalization.d_min) and np.isclose(s["d_max"], ref.normalization.d_max)
    vals = sp[sp > 0]
    assert np.isclose(s["d_min"], 0.8 * np.percentile(vals, 2), rtol=1e-5)
    np.testing.assert_array_equal(s["dense"][0], ref.dense)
    np.testing.assert_array_equal(s["distance"][0], ref.distance)
    gt_n = np.clip((s["gt_depth"][0] - s["d_min"]) / (s["d_max"] - s["d_min"]), 0, 1)
    np.testing.assert_allclose(s["depth"][0], gt_n, atol=1e-6)
    assert s["image"].min() >= -1 and s["image"].max() <= 1 and s["image"].shape == (3, 60, 80)


def test_training_conditioning_equals_pipeline_conditioning():
    """The dense / distance maps the model trains on are the ones the pipeline builds at inference."""
    from murre.depth.model.tiny import build_tiny_pipeline

    pipe = build_tiny_pipeline(0)
    image, depth, pts = _plane_frame(H=48, W=64)
    s = make_sample(image, depth, pts, (48, 64), None, None, {"knn_k": pipe.config.knn_k})
    img01 = torch.from_numpy((s["image"] + 1) / 2).clamp(0, 1)
    view = pipe._prepare_view(0, img01, s["sparse_depth"][0], 0, True, None, None, None)
    np.testing.assert_array_equal(view.dense[0, 0, :48, :64].numpy(), s["dense"][0])
    np.testing.assert_array_equal(view.distance[0, 0, :48, :64].numpy(), s["distance"][0])


def test_invalid_gt_is_masked_and_filled():
    image, depth, pts = _plane_frame()
    depth[:, :10] = 0.0
    depth[0, 20] = np.nan
    s = make_sample(image, depth, pts, (60, 80), None, None, {"knn_k": 3})
    valid = s["depth_valid"][0]
    assert not valid[:, :10].any() and not valid[0, 20] and valid[:, 30:].all()
    np.testing.assert_array_equal(s["depth"][0][~valid], s["dense"][0][~valid])


def test_too_few_points_raise_sample_error():
    image, depth, pts = _plane_frame(n=3)
    with pytest.raises(SampleError, match="min_points"):
        make_sample(image, depth, pts, (60, 80), None, None, {"knn_k": 3}, min_points=8)


def test_median_gt_scale():
    image, depth, pts = _plane_frame()
    s = make_sample(image, depth * 7.0, pts, (60, 80), None, None, {"knn_k": 3}, gt_scale="median")
    assert abs(float(s["gt_scale"]) - 1 / 7.0) < 2e-3
    m = s["sparse_depth"][0] > 0
    np.testing.assert_allclose(s["sparse_depth"][0][m], s["gt_depth"][0][m], rtol=0.03)


def test_augmentations_are_consistent_and_seeded():
    image, depth, pts = _plane_frame(H=10, W=20)
    im2, d2, p2 = hflip(image, depth, pts)
    np.testing.assert_array_equal(im2[:, ::-1], image)
    np.testing.assert_allclose(p2.u, 20 - pts.u)
    col = np.floor(pts.u).astype(int)
    np.testing.assert_array_equal(np.floor(p2.u).astype(int), 19 - col)
    kept = drop_points(pts, 0.99, np.random.default_rng(0), min_points=16)
    assert len(kept) == 16
    aug = AugmentationConfig()
    a = make_sample(image, depth, pts, (10, 20), np.random.default_rng(5), aug, {"knn_k": 1}, min_points=1)
    b = make_sample(image, depth, pts, (10, 20), np.random.default_rng(5), aug, {"knn_k": 1}, min_points=1)
    np.testing.assert_array_equal(a["sparse_depth"], b["sparse_depth"])


# ----------------------------------------------------------------------------------------------
# sampler
# ----------------------------------------------------------------------------------------------

def test_mixture_sampler_one_source_per_batch_and_probabilities():
    s = MixtureBatchSampler([30, 10], [0.8, 0.2], batch_size=4, num_batches=400, seed=3)
    batches = list(s)
    assert len(batches) == 400
    assert all(len({b[0] for b in batch}) == 1 for batch in batches)
    frac = np.mean([batch[0][0] == 0 for batch in batches])
    assert 0.72 < frac < 0.88
    assert [b for b in MixtureBatchSampler([30, 10], [0.8, 0.2], 4, 400, seed=3)] == batches  # deterministic
    first_pass = [i for batch in batches if batch[0][0] == 1 for (_, i, *_r) in batch][:10]
    assert sorted(first_pass) == list(range(10))  # without replacement within a pass


def test_mixture_sampler_ranks_disjoint_and_resume():
    r0 = list(MixtureBatchSampler([50], None, 2, 10, seed=1, rank=0, world_size=2))
    r1 = list(MixtureBatchSampler([50], None, 2, 10, seed=1, rank=1, world_size=2))
    for a, b in zip(r0, r1):
        assert not {x[1] for x in a} & {x[1] for x in b}
    s = MixtureBatchSampler([50], None, 2, 10, seed=1, rank=0, world_size=2)
    s.set_resume(0, 6)
    assert list(s) == r0[6:]
    s.set_resume(0, 10)  # after the last step of epoch 0: epoch 1 from the start
    assert s.epoch == 1 and len(list(s)) == 10
    assert [b[0][3:] for b in r0[:2]] == [(0, 0), (0, 1)]  # (epoch, step) travel with every item


# ----------------------------------------------------------------------------------------------
# scene folders and synthetic scenes
# ----------------------------------------------------------------------------------------------

def test_scene_folder_prepare_is_resumable_and_frames_match(synth_scene, tmp_path):
    from murre.datasets.scene_folder import SceneFolderSource

    src = SceneFolderSource(synth_scene.root.parent, name="scenes")
    assert src.frames() == []  # nothing prepared yet: no points
    assert src.prepare(log=lambda s: None) == {"done": 1, "cached": 0, "failed": 0}
    assert src.prepare(log=lambda s: None) == {"done": 0, "cached": 1, "failed": 0}
    assert len(src.frames()) == 6
    ds = FrameDataset(src, (60, 80), conditioning={"knn_k": 3})
    s = ds[0]
    m = s["sparse_depth"][0] > 0
    rel = np.abs(s["sparse_depth"][0][m] / s["gt_depth"][0][m] - 1)
    assert m.sum() >= 8 and np.median(rel) < 0.02
    bad = tmp_path / "broken" / "images"
    bad.mkdir(parents=True)
    (bad / "a.png").write_bytes(b"")
    src2 = SceneFolderSource(tmp_path, name="broken")
    assert src2.prepare(log=lambda s: None)["failed"] == 1
    assert (tmp_path / "broken" / "murre" / "prep_failed.json").is_file()


def test_prepared_scene_is_prepared_again_when_an_sfm_default_changes(synth_scene, tmp_path, monkeypatch):
    """The preparation marker's fingerprint covers the SfM options' defaults, not only the overrides: a
    prepared cache from before a default changed (issue 16's denser features doubled the synthetic scenes'
    points) must not be reused silently.  Spelling out today's defaults is the same preparation."""
    import dataclasses
    import shutil

    import murre.datasets.scene_folder
    import murre.sfm
    from murre.datasets.scene_folder import prepare_scene

    scene = tmp_path / "scene"
    shutil.copytree(synth_scene.root, scene, ignore=shutil.ignore_patterns("murre"))
    quiet = dict(log=lambda s: None)
    assert prepare_scene(scene, {}, **quiet)["status"] == "done"
    assert prepare_scene(scene, {}, **quiet)["status"] == "cached"
    angle = murre.sfm.SfmOptions().min_triangulation_angle
    assert prepare_scene(scene, {"min_triangulation_angle": angle}, **quiet)["status"] == "cached"

    @dataclasses.dataclass
    class NewDefaults(murre.sfm.SfmOptions):
        min_triangulation_angle: float | str = 3.0 if angle == "auto" else angle + 1.0

    monkeypatch.setattr(murre.datasets.scene_folder, "SfmOptions", NewDefaults)
    assert prepare_scene(scene, {}, **quiet)["status"] == "done"


# ----------------------------------------------------------------------------------------------
# Hypersim, written in its published layout from the synthetic scene
# ----------------------------------------------------------------------------------------------

def _write_hypersim(scene, root, mpu=0.0254):
    import h5py

    from murre.scene import invert_pose
    from murre.scene.images import read_rgb

    sd = root / "ai_001_001"
    img_dir, geo_dir, cam_dir = (sd / "images" / "scene_cam_00_final_hdf5", sd / "images" / "scene_cam_00_geometry_hdf5",
                                 sd / "_detail" / "cam_00")
    for d in (img_dir, geo_dir, cam_dir):
        d.mkdir(parents=True)
    (sd / "_detail" / "metadata_scene.csv").write_text(f"parameter_name,parameter_value\nmeters_per_asset_unit,{mpu}\n")
    positions, orientations = [], []
    for i, v in enumerate(scene.views):
        rgb = read_rgb(scene.image_path(v.name))
        depth = scene.load_depth(v.name)
        K = v.K
        W, H = v.width, v.height
        uu = (np.arange(W) + 0.5 - K[0, 2]) / K[0, 0]
        vv = (np.arange(H) + 0.5 - K[1, 2]) / K[1, 1]
        ray = np.sqrt(uu[None] ** 2 + vv[:, None] ** 2 + 1)
        dist = np.where(depth > 0, depth * ray, np.nan).astype(np.float16)
        with h5py.File(img_dir / f"frame.{i:04d}.color.hdf5", "w") as f:
            f["dataset"] = (rgb ** 2.2 * 3.0).astype(np.float16)  # linear HDR, arbitrary exposure
        with h5py.File(geo_dir / f"frame.{i:04d}.depth_meters.hdf5", "w") as f:
            f["dataset"] = dist
        with h5py.File(geo_dir / f"frame.{i:04d}.render_entity_id.hdf5", "w") as f:
            f["dataset"] = np.where(depth > 0, 1, -1).astype(np.int32)
        c2w = invert_pose(v.cam_from_world)
        orientations.append(c2w[:, :3] @ np.diag([1.0, -1.0, -1.0]))  # OpenCV -> OpenGL camera axes
        positions.append(c2w[:, 3] / mpu)  # asset units
    with h5py.File(cam_dir / "camera_keyframe_positions.hdf5", "w") as f:
        f["dataset"] = np.array(positions)
    with h5py.File(cam_dir / "camera_keyframe_orientations.hdf5", "w") as f:
        f["dataset"] = np.array(orientations)
    n = len(scene.views)
    with open(root / "metadata_images_split_scene_v1.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scene_name", "camera_name", "frame_id", "included_in_public_release", "exclude_reason",
                    "split_partition_name"])
        for i in range(n):
            w.writerow(["ai_001_001", "cam_00", i, "False" if i == n - 1 else "True", "", "val" if i == 0 else "train"])
        w.writerow(["ai_002_001", "cam_00", 0, "True", "", "train"])
    fx = np.tan(np.deg2rad(60) / 2)
    fy = fx * scene.views[0].height / scene.views[0].width
    cols = [f"M_cam_from_uv_{i}{j}" for i in range(3) for j in range(3)]
    with open(root / "metadata_camera_parameters.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scene_name"] + cols)
        w.writerow(["ai_001_001", fx, 0, 0, 0, fy, 0, 0, 0, -1])
        w.writerow(["ai_002_001", fx, 0, 0, 0, fy, 0, 0.1, 0, -1])  # tilt-shift: not a pinhole
    return sd


def test_hypersim_reader_on_published_layout(synth_scene, tmp_path):
    from murre.datasets.hypersim import HypersimSource, hypersim_tonemap

    root = tmp_path / "hypersim"
    _write_hypersim(synth_scene, root)
    split = tmp_path / "split.txt"
    split.write_text("# comment\n@official:train\n-ai_001_001 cam_00 3\n")
    src = HypersimSource(root, tmp_path / "prep", split_file=split, keep_prepared_images=False)
    sel = src.selected()
    assert ("ai_001_001", "cam_00", 0) not in sel  # val partition
    assert ("ai_001_001", "cam_00", 3) not in sel  # excluded
    assert ("ai_001_001", "cam_00", 5) not in sel  # not in the public release
    assert src.intrinsics("ai_002_001") is None  # tilt-shift scene
    np.testing.assert_allclose(src.intrinsics("ai_001_001"), synth_scene.views[0].K, rtol=1e-6)
    stats = src.prepare(log=lambda s: None)
    assert stats["done"] == 1
    assert src.prepare(log=lambda s: None)["cached"] == 1
    frames = src.frames()
    assert [f.name for f in frames] == ["cam_00/frame.0001.png", "cam_00/frame.0002.png", "cam_00/frame.0004.png"]
    f = frames[0]
    gt = synth_scene.load_depth(synth_scene.views[1].name)
    d = src.load_depth(f)
    np.testing.assert_allclose(d[gt > 0], gt[gt > 0], rtol=2e-3)  # distance -> planar, float16 storage
    assert (d[gt == 0] == 0).all()
    img = src.load_image(f)
    assert img.shape == (120, 160, 3) and img.dtype == np.float32
    lin = img ** 2.2  # undo the gamma: the 90th percentile of the linear brightness maps to 0.8 ** 2.2
    b = 0.3 * lin[..., 0] + 0.59 * lin[..., 1] + 0.11 * lin[..., 2]
    assert abs(np.percentile(b[gt > 0], 90) - 0.8 ** 2.2) < 0.01
    # the triangulated points (from the converted cameras, in metres) lie on the GT depth
    pts = src.load_points(f)
    z_gt = gt[np.floor(pts.v).astype(int), np.floor(pts.u).astype(int)]
    ok = z_gt > 0
    assert ok.sum() > 20 and np.median(np.abs(pts.z[ok] / z_gt[ok] - 1)) < 0.01
    assert hypersim_tonemap(np.zeros((4, 4, 3)), np.zeros((4, 4), bool)).max() == 0


# ----------------------------------------------------------------------------------------------
# 3D Ken Burns, written in its published layout
# ----------------------------------------------------------------------------------------------

def test_kenburns_reader_on_published_layout(tmp_path):
    from murre.datasets.kenburns import KenBurnsSource, kenburns_intrinsics
    from murre.scene.images import read_rgb
    from murre.scene.synthetic import SyntheticSceneConfig, generate_scene

    scene = generate_scene(tmp_path / "src", SyntheticSceneConfig(seed=11, kind="object", num_views=8, width=192,
                                                                  height=192, fov_deg=65.0))
    root = tmp_path / "kb"
    seq = root / "demo-flying"
    (root / "demo-flying-depth").mkdir(parents=True)
    seq.mkdir()
    import shutil

    by_name = {}
    for i, v in enumerate(scene.views):
        sample, view = i // 4 + 1, ("tl", "tr", "bl", "br")[i % 4]
        by_name[f"{sample:05d}-{view}-image.png"] = v
        shutil.copy(scene.image_path(v.name), seq / f"{sample:05d}-{view}-image.png")
        write_exr(root / "demo-flying-depth" / f"{sample:05d}-{view}-depth.exr", scene.load_depth(v.name) * 100.0,
                  compression="ZIP")
        (seq / f"{sample:05d}-meta.json").write_text(json.dumps({"intSample": sample, "fltFov": 65.0}))
    src = KenBurnsSource(root, tmp_path / "prep", sequences=["demo-flying"], views=("tl", "tr", "bl", "br"))
    assert src.frames() == []
    stats = src.prepare(log=lambda s: None)
    assert stats["done"] == 1, stats
    frames = src.frames()
    assert len(frames) >= 6 and frames[0].name == "00001-bl-image.png"  # sorted by file name
    v = by_name[frames[0].name]
    np.testing.assert_allclose(kenburns_intrinsics(src.fov("demo-flying", frames[0].name), 192, 192), v.K)
    d = src.load_depth(frames[0])
    np.testing.assert_allclose(d, scene.load_depth(v.name) * 100.0, rtol=1e-6)
    np.testing.assert_array_equal(src.load_image(frames[0]), read_rgb(scene.image_path(v.name)))
    ds = FrameDataset(src, (96, 128), conditioning={"knn_k": 3})  # 192x192 -> cover 128 wide -> centre crop
    s = ds[0]
    m = s["sparse_depth"][0] > 0
    # SfM has an arbitrary scale: the GT (x100) is brought to it per view
    assert np.median(np.abs(s["sparse_depth"][0][m] / s["gt_depth"][0][m] - 1)) < 0.05
    assert s["gt_scale"] < 0.1


# ----------------------------------------------------------------------------------------------
# data module and preparation script
# ----------------------------------------------------------------------------------------------

def test_prepare_script_and_datamodule(tmp_path):
    import importlib.util

    from hydra.utils import instantiate

    from tests.helpers.training import compose, debug_overrides

    spec = importlib.util.spec_from_file_location("prep", os.path.join(os.path.dirname(__file__), "..", "scripts",
                                                                       "prepare_training_data.py"))
    prep = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(prep)
    data = tmp_path / "data"
    assert prep.main([f"paths.data_dir={data}", "experiment=debug"]) == 0
    marker = next(data.rglob("prep.json"))
    mtime = marker.stat().st_mtime_ns
    assert prep.main([f"paths.data_dir={data}", "experiment=debug"]) == 0
    assert marker.stat().st_mtime_ns == mtime  # resumable: nothing redone
    cfg = compose(debug_overrides(data, tmp_path / "out", "data.prepare=false"))
    dm = instantiate(cfg.data)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch["image"].shape == (2, 3, 48, 64) and batch["position"].tolist() == [[0, 0], [0, 0]]
    assert batch["depth_valid"].dtype == torch.bool
    val = next(iter(dm.val_dataloader()))
    assert val["image"].shape[0] == 2
    ds = MixtureDataset(dm.train_sets)
    assert len(ds) == 12
