"""MurrePipeline end to end with tiny random components (no network)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from murre import MurrePipeline, MurrePipelineOutput
from murre.depth.model.codec import decode_depth
from murre.depth.model.text import encode_empty_prompt
from murre.depth.model.tiny import save_tiny_release, save_tiny_stable_diffusion
from murre.depth.pipeline import ensemble_median, pad_to_multiple, processing_size, unpad
from murre.depth.sparse import ViewPoints, save_view_points, sparse_path

pytestmark = pytest.mark.usefixtures("one_thread")


KW = dict(num_inference_steps=2, ensemble_size=3, processing_resolution=0, show_progress_bar=False)


def make_view(H: int, W: int, seed: int = 0, density: float = 0.15):
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    sparse = np.zeros((H, W), np.float32)
    m = rng.random((H, W)) < density
    yy, xx = np.mgrid[:H, :W]
    sparse[m] = (2.0 + 0.05 * xx + 0.03 * yy)[m]
    return img, sparse


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    return save_tiny_release(tmp_path_factory.mktemp("murre") / "release")


@pytest.fixture(scope="module")
def pipe(release):
    return MurrePipeline.from_pretrained(release, device="cpu", dtype="fp32")


def test_release_layout_loads_offline_and_drops_text_encoder(release, pipe):
    from murre.depth.model.loading import load_text_encoder, load_tokenizer
    assert isinstance(pipe, MurrePipeline) and pipe.text_encoder is None and pipe.tokenizer is None
    expected = encode_empty_prompt(load_tokenizer(release / "tokenizer"), load_text_encoder(release / "text_encoder"))
    torch.testing.assert_close(pipe.empty_text_embedding, expected)
    assert pipe.pad_multiple == 4 and pipe.latent_factor == 2
    assert pipe.unet.dtype == torch.float32


def test_end_to_end_odd_size_native(pipe):
    img, sp = make_view(13, 17)
    out = pipe(img, sp, generator=gen(), **KW)
    assert isinstance(out, MurrePipelineOutput)
    assert out.depth.shape == out.depth_normalized.shape == out.uncertainty.shape == (13, 17)
    assert out.depth.dtype == np.float32 and np.isfinite(out.depth).all()
    assert out.latents.shape == (3, 4, 8, 10) == pipe.latent_shape(13, 17, 3, 0)  # padded 16 x 20
    assert 0 <= out.depth_normalized.min() and out.depth_normalized.max() <= 1
    assert out.alignment.method == "ransac" and out.alignment.num_points == int((sp > 0).sum())
    assert set(out.timings) >= {"encode", "denoise", "decode", "align", "total"}
    assert (out.uncertainty >= 0).all()


def test_processing_resolution_and_match_input(pipe):
    img, sp = make_view(13, 17, seed=1)
    assert processing_size(13, 17, 20) == (15, 20)
    small = pipe(img, sp, generator=gen(), **{**KW, "processing_resolution": 20}, match_input_resolution=False)
    assert small.depth.shape == (15, 20) and small.latents.shape == (3, 4, 8, 10)
    full = pipe(img, sp, generator=gen(), **{**KW, "processing_resolution": 20})
    assert full.depth.shape == (13, 17)
    # Alignment uses the raw sparse depth at the output resolution.
    assert full.alignment.num_points == int((sp > 0).sum())


def test_pad_unpad_replicate():
    x = torch.arange(2 * 3 * 5 * 7, dtype=torch.float32).reshape(2, 3, 5, 7)
    p = pad_to_multiple(x, 4)
    assert p.shape == (2, 3, 8, 8)
    assert torch.equal(p[..., 5:, :7], x[..., 4:5, :].expand(-1, -1, 3, -1))
    assert torch.equal(p[..., :5, 7:], x[..., :, 6:7])
    assert torch.equal(unpad(p, 5, 7), x)
    assert pad_to_multiple(x[..., :4, :4], 4) is not None and pad_to_multiple(x[..., :4, :4], 4).shape[-2:] == (4, 4)


def test_determinism_and_seed(pipe):
    img, sp = make_view(12, 16, seed=2)
    a = pipe(img, sp, generator=gen(5), **KW)
    b = pipe(img, sp, generator=gen(5), **KW)
    c = pipe(img, sp, generator=gen(6), **KW)
    assert np.array_equal(a.depth, b.depth) and torch.equal(a.latents, b.latents)
    assert not np.array_equal(a.depth_normalized, c.depth_normalized)
    # batch size only groups the work: same result
    d = pipe(img, sp, generator=gen(5), **KW, batch_size=1)
    np.testing.assert_allclose(d.depth, a.depth, rtol=1e-5, atol=1e-5)


def test_ensemble_median_math():
    x = torch.tensor([[[1.0]], [[5.0]], [[2.0]]])
    med, mad = ensemble_median(x)
    assert med.item() == 2.0 and mad.item() == 1.0  # |1-2|, |5-2|, |2-2| -> median 1
    y = torch.tensor([[[1.0]], [[2.0]], [[3.0]], [[10.0]]])
    med, mad = ensemble_median(y)
    assert med.item() == 2.5 and mad.item() == 1.0  # deviations 1.5, .5, .5, 7.5 -> (0.5 + 1.5) / 2
    r = torch.rand(5, 4, 6)
    med, mad = ensemble_median(r)
    np.testing.assert_allclose(med.numpy(), np.median(r.numpy(), 0), rtol=1e-6)
    np.testing.assert_allclose(mad.numpy(), np.median(np.abs(r.numpy() - np.median(r.numpy(), 0)), 0), rtol=1e-6)
    single, none = ensemble_median(r[:1])
    assert none is None and torch.equal(single, r[0])


def test_latents_round_trip(pipe):
    img, sp = make_view(12, 16, seed=3)
    out = pipe(img, sp, generator=gen(1), **KW)
    members = decode_depth(pipe.vae, out.latents)[:, 0, :12, :16]
    med, mad = ensemble_median(members)
    np.testing.assert_allclose(out.depth_normalized, med.numpy(), atol=1e-6)
    norm = out.normalization
    np.testing.assert_allclose(out.uncertainty, mad.numpy() * norm.range * abs(out.alignment.scale), rtol=1e-5,
                               atol=1e-6)
    # explicit initial latents == the generator's draw
    noise = torch.randn(pipe.latent_shape(12, 16, 3, 0), generator=gen(1))
    again = pipe(img, sp, latents=noise, **KW)
    assert np.array_equal(again.depth, out.depth)


def test_save_load_round_trip(pipe, tmp_path):
    pipe.register_to_config(default_ensemble_size=2)
    try:
        pipe.save_pretrained(tmp_path / "saved")
    finally:
        pipe.register_to_config(default_ensemble_size=5)
    assert not (tmp_path / "saved" / "text_encoder").exists()
    index = json.loads((tmp_path / "saved" / "model_index.json").read_text())
    assert index["_class_name"] == "MurrePipeline" and index["default_ensemble_size"] == 2
    back = MurrePipeline.from_pretrained(tmp_path / "saved", device="cpu", dtype="fp32")
    assert back.config.default_ensemble_size == 2
    torch.testing.assert_close(back.empty_text_embedding, pipe.empty_text_embedding)
    img, sp = make_view(8, 12, seed=4)
    a = pipe(img, sp, generator=gen(), **KW)
    b = back(img, sp, generator=gen(), **KW)
    assert np.array_equal(a.depth, b.depth)
    with pytest.raises(ValueError, match="safetensors"):
        pipe.save_pretrained(tmp_path / "x", safe_serialization=False)


@pytest.mark.parametrize("change, match", [
    (dict(sparse_depth=np.zeros((5, 5), np.float32)), "sparse_depth must be"),
    (dict(sparse_depth=-np.ones((8, 12), np.float32)), "negative"),
    (dict(sparse_depth=np.full((8, 12), np.nan, np.float32)), "non-finite"),
    (dict(sparse_depth=[[1.0]]), "numpy array or ViewPoints"),
    (dict(image=np.zeros((8, 12), np.uint8)), r"\(H, W, 3\)"),
    (dict(image=np.full((8, 12, 3), 2.0, np.float32)), r"\[0, 1\]"),
    (dict(image="a.png"), "PIL image"),
    (dict(num_inference_steps=0), "num_inference_steps"),
    (dict(ensemble_size=1.5), "ensemble_size"),
    (dict(processing_resolution=-1), "processing_resolution"),
    (dict(alignment="icp"), "alignment must be one of"),
    (dict(batch_size=0), "batch_size"),
    (dict(max_depth=-1.0), "max_depth"),
    (dict(generator=123), "generator"),
    (dict(latents=torch.zeros(3, 4, 2, 2)), r"latents must be a tensor of shape \(3, 4, 4, 6\)"),
])
def test_check_inputs_errors(pipe, change, match):
    img, sp = make_view(8, 12)
    args = dict(image=img, sparse_depth=sp, **KW)
    args.update(change)
    with pytest.raises(ValueError, match=match):
        pipe(**args)


def test_viewpoints_input_and_sparse_resizing(pipe):
    H, W = 12, 16
    img, sp = make_view(H, W, seed=5, density=0.3)
    rows, cols = np.nonzero(sp)
    n = rows.size
    vp = ViewPoints("v", W, H, cols + 0.5, rows + 0.5, sp[rows, cols].astype(np.float64), np.zeros(n),
                    np.full(n, 3))
    for res in (0, 8, 24):
        a = pipe._prepare_view(0, img, sp, res, True, None, None, None)
        b = pipe._prepare_view(0, img, vp, res, True, None, None, None)
        assert np.array_equal(a.cond.dense, b.cond.dense) and np.array_equal(a.cond.valid, b.cond.valid)
        # depth values are re-rasterised, never interpolated
        assert set(np.round(a.cond.sparse[a.cond.valid], 6)) <= set(np.round(
            a.cond.normalization.normalize(sp[sp > 0]), 6))
        assert np.array_equal(a.target, sp)  # alignment target: the raw map at the output resolution
    out_map = pipe(img, sp, generator=gen(), **KW)
    out_vp = pipe(img, vp, generator=gen(), **KW)
    assert np.array_equal(out_map.depth, out_vp.depth)
    with pytest.raises(ValueError, match="ViewPoints 'v' are for a 16x12 image, but the image is"):
        pipe(np.zeros((10, 16, 3), np.uint8), vp, **KW)


def test_image_types_agree(pipe):
    from PIL import Image
    img, sp = make_view(8, 12, seed=6)
    a = pipe(img, sp, generator=gen(), **KW)
    b = pipe(Image.fromarray(img), sp, generator=gen(), **KW)
    c = pipe(torch.from_numpy(img).permute(2, 0, 1).float() / 255, sp, generator=gen(), **KW)
    assert np.array_equal(a.depth, b.depth)
    np.testing.assert_allclose(a.depth, c.depth, rtol=1e-5, atol=1e-5)


def test_max_depth_and_alignment_modes(pipe):
    img, sp = make_view(12, 16, seed=7, density=0.4)
    far = sp > np.percentile(sp[sp > 0], 70)
    out = pipe(img, sp, generator=gen(), **KW, max_depth=float(sp[far].min()) - 1e-3, alignment="least_squares")
    assert out.alignment.num_points == int(((sp > 0) & ~far).sum())
    none = pipe(img, sp, generator=gen(), **KW, alignment="none")
    assert none.alignment.scale == 1.0 and none.alignment.shift == 0.0
    n = none.normalization
    np.testing.assert_allclose(none.depth, none.depth_normalized * n.range + n.d_min, rtol=1e-5)


def test_predict_views_batches_across_views(pipe):
    views = [make_view(12, 16, seed=10), make_view(9, 13, seed=11), make_view(12, 16, seed=12)]
    gens = [gen(i) for i in range(3)]
    outs = pipe.predict_views([v[0] for v in views], [v[1] for v in views], generator=gens, batch_size=4,
                              **{k: v for k, v in KW.items()})
    for i, (img, sp) in enumerate(views):
        single = pipe(img, sp, generator=gen(i), **KW)
        assert outs[i].depth.shape == img.shape[:2]
        np.testing.assert_allclose(outs[i].depth, single.depth, rtol=1e-4, atol=1e-5)


def test_lcm_scheduler_one_step(release):
    p = MurrePipeline.from_pretrained(release, device="cpu", dtype="fp32").set_scheduler("lcm")
    assert type(p.scheduler).__name__ == "LCMScheduler"
    img, sp = make_view(8, 12, seed=8)
    a = p(img, sp, generator=gen(), **{**KW, "num_inference_steps": 1})
    b = p(img, sp, generator=gen(), **{**KW, "num_inference_steps": 2})
    c = p(img, sp, generator=gen(), **{**KW, "num_inference_steps": 2})
    assert np.isfinite(a.depth).all() and np.array_equal(b.depth, c.depth)
    with pytest.raises(ValueError, match="scheduler must be one of"):
        p.set_scheduler("euler")


def test_bf16_channels_last_close_to_fp32(release, pipe):
    p16 = MurrePipeline.from_pretrained(release, device="cpu", dtype="bf16", channels_last=True)
    assert p16.unet.dtype == torch.bfloat16
    assert p16.unet.conv_in.weight.is_contiguous(memory_format=torch.channels_last)
    img, sp = make_view(16, 24, seed=9)
    a = pipe(img, sp, generator=gen(), **KW)
    b = p16(img, sp, generator=gen(), **KW)
    diff = np.abs(a.depth_normalized - b.depth_normalized)
    print(f"bf16 vs fp32 normalised depth: max {diff.max():.4f}, mean {diff.mean():.4f}")
    assert np.isfinite(b.depth).all() and diff.max() < 0.05


def test_from_stable_diffusion(tmp_path):
    save_tiny_stable_diffusion(tmp_path / "sd")
    p = MurrePipeline.from_stable_diffusion(tmp_path / "sd", scheduler_config={"timestep_spacing": "trailing"})
    assert p.unet.conv_in.in_channels == 13 and p.text_encoder is None
    assert type(p.scheduler).__name__ == "DDIMScheduler" and p.scheduler.config.timestep_spacing == "trailing"
    assert p.unet.training is False or p.unet.conv_in.weight.requires_grad
    img, sp = make_view(8, 12)
    assert p(img, sp, generator=gen(), **KW).depth.shape == (8, 12)
    p.save_pretrained(tmp_path / "murre")
    assert MurrePipeline.from_pretrained(tmp_path / "murre", dtype="fp32").unet.conv_in.in_channels == 13
    with pytest.raises(ValueError, match="already a Murre checkpoint"):
        MurrePipeline.from_stable_diffusion(tmp_path / "murre")


def test_from_pretrained_errors(tmp_path):
    from murre.depth.model.loading import CheckpointError
    with pytest.raises(CheckpointError, match="does not exist"):
        MurrePipeline.from_pretrained(tmp_path / "missing")
    save_tiny_release(tmp_path / "four", unet_in_channels=4)
    with pytest.raises(CheckpointError, match="in_channels=4"):
        MurrePipeline.from_pretrained(tmp_path / "four")


# ---------------------------------------------------------------- many views: API and script
def _scene(tmp_path, names=("a.png", "sub/b.png", "c.png")):
    from PIL import Image
    work, images = tmp_path / "scene" / "murre", tmp_path / "undistorted"
    for i, name in enumerate(names):
        img, sp = make_view(12, 16, seed=20 + i, density=0.3)
        (images / name).parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(img).save(images / name)
        rows, cols = np.nonzero(sp)
        n = rows.size
        vp = ViewPoints(name, 16, 12, cols + 0.5, rows + 0.5, sp[rows, cols].astype(np.float64), np.zeros(n),
                        np.full(n, 3))
        save_view_points(vp, sparse_path(work, name))
    return work, images, list(names)


def test_predict_scene_outputs_and_resume(pipe, tmp_path):
    import cv2

    from murre.depth.predict import depth_files, predict_scene
    work, images, names = _scene(tmp_path)
    s1 = predict_scene(pipe, work, images, names, views_per_batch=2, progress=False, **KW)
    assert s1.predicted == names and not s1.skipped
    for n in names:
        f = depth_files(work, n)
        depth = np.load(f.depth)
        assert depth.dtype == np.float32 and depth.shape == (12, 16)
        meta = json.loads(f.meta.read_text())
        png = cv2.imread(str(f.png16), cv2.IMREAD_UNCHANGED)
        assert png.dtype == np.uint16 and png.max() == 65535
        np.testing.assert_allclose(png * meta["png16_scale"], depth, atol=meta["png16_scale"] * 0.51)
        assert np.load(f.uncertainty).shape == (12, 16)
        assert cv2.imread(str(f.color)).shape == (12, 16, 3)
    assert not list(work.rglob(".tmp_*"))
    before = depth_files(work, names[0]).depth.stat().st_mtime_ns
    s2 = predict_scene(pipe, work, images, names, progress=False, **KW)
    assert s2.skipped == names and not s2.predicted
    assert depth_files(work, names[0]).depth.stat().st_mtime_ns == before
    # a view's result does not depend on batching / resumption
    depth_files(work, names[1]).meta.unlink()
    old = np.load(depth_files(work, names[1]).depth)
    s3 = predict_scene(pipe, work, images, names, views_per_batch=1, progress=False, **KW)
    assert s3.predicted == [names[1]]
    np.testing.assert_allclose(np.load(depth_files(work, names[1]).depth), old, rtol=1e-5, atol=1e-6)


def test_predict_scene_stage_arguments(pipe, tmp_path):
    """What reconstruct's depth stage passes to the one per-view loop: its own fingerprint, the SfM cameras'
    sizes (an image of another size is named), depth.min_points (a view below it is written without depth)."""
    from murre.depth.predict import depth_files, is_finished, predict_scene
    from murre.depth.sparse import load_view_points
    from murre.scene import SceneError
    work, images, names = _scene(tmp_path)
    counts = {n: len(load_view_points(sparse_path(work, n))) for n in names}
    few = min(counts, key=counts.get)
    assert sorted(counts.values())[0] < sorted(counts.values())[1]  # one view below the threshold
    sizes = {n: (16, 12) for n in names}
    s = predict_scene(pipe, work, images, names, progress=False, fingerprint="stage-fp", sizes=sizes,
                      min_points=counts[few] + 1, **KW)
    assert s.empty == [few] and s.predicted == [n for n in names if n != few]
    note = f"only {counts[few]} SfM point(s) (< min_points={counts[few] + 1}): no depth"
    assert s.notes == [f"warning: view {few!r}: {note}"]
    meta = json.loads(depth_files(work, few).meta.read_text())
    assert meta["settings"]["note"] == note and meta["settings"]["fingerprint"] == "stage-fp"
    assert np.load(depth_files(work, few).depth).shape == (12, 16) and not np.load(depth_files(work, few).depth).any()
    assert all(is_finished(work, n, "stage-fp") for n in names)
    with pytest.raises(SceneError, match=r"image is 16x12 but its SfM camera is 20x15"):
        predict_scene(pipe, work, images, names, overwrite=True, progress=False, sizes={n: (20, 15) for n in names},
                      **KW)
    (images / names[1]).unlink()
    with pytest.raises(SceneError, match=f"{names[1]}: image not found"):
        predict_scene(pipe, work, images, names, overwrite=True, progress=False, **KW)


def test_conditioning_override_leaves_the_checkpoint_config(pipe, tmp_path, monkeypatch):
    """reconstruct's conditioning.* overrides reach build_conditioning as call arguments (predict_scene ->
    predict_views): the loaded pipeline's config is unchanged afterwards (it used to be rewritten with
    register_to_config)."""
    import murre.depth.pipeline as mp
    from murre.depth.predict import predict_scene
    work, images, names = _scene(tmp_path, names=("a.png",))
    real, seen = mp.build_conditioning, []

    def spy(*a, **k):
        seen.append({key: k[key] for key in ("knn_k", "use_distance", "keep_near_outliers")})
        return real(*a, **k)

    monkeypatch.setattr(mp, "build_conditioning", spy)
    before = dict(pipe.config)
    predict_scene(pipe, work, images, names, progress=False, conditioning={"knn_k": 1, "use_distance": False,
                                                                           "keep_near_outliers": None}, **KW)
    assert dict(pipe.config) == before
    assert seen == [{"knn_k": 1, "use_distance": False, "keep_near_outliers": before["keep_near_outliers"]}]
    seen.clear()
    pipe(*make_view(12, 16, seed=4), generator=gen(), **KW)  # no override: the checkpoint's
    assert seen == [{k: before[k] for k in ("knn_k", "use_distance", "keep_near_outliers")}]
    with pytest.raises(ValueError, match="knn_k must be an integer >= 0"):
        pipe(*make_view(12, 16, seed=4), generator=gen(), knn_k=-1, **KW)


def test_predict_scene_runs_the_baseline(tmp_path):
    """The KNN baseline goes through the same loop (murre.depth.baseline.BaselineSource): no image is read, the depth
    is baseline_depth's at the capped size, the sidecar records the baseline's options."""
    import shutil

    from murre.depth.baseline import BaselineOptions, BaselineSource, baseline_depth
    from murre.depth.predict import depth_files, predict_scene
    from murre.depth.sparse import load_view_points
    work, images, names = _scene(tmp_path)
    shutil.rmtree(images)
    with pytest.raises(ValueError, match="needs the views' sizes"):
        predict_scene(BaselineSource(), work, images, names, progress=False)
    s = predict_scene(BaselineSource(BaselineOptions(min_points=1)), work, images, names, progress=False,
                      fingerprint="fp", sizes={n: (16, 12) for n in names}, max_resolution=8)
    assert s.predicted == names and len(s.capped) == 3
    for n in names:
        got = np.load(depth_files(work, n).depth)
        want = baseline_depth(load_view_points(sparse_path(work, n)), 8, 6, BaselineOptions(min_points=1)).depth
        assert got.shape == (6, 8) and np.array_equal(got, want)
        st = json.loads(depth_files(work, n).meta.read_text())["settings"]
        assert st["source"] == "baseline" and st["knn_k"] == 3 and st["max_resolution"] == 8 and st["fingerprint"] == "fp"


def _predict_depth_script():
    import importlib.util
    from pathlib import Path
    spec = importlib.util.spec_from_file_location(
        "predict_depth", Path(__file__).resolve().parents[1] / "scripts" / "predict_depth.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_predict_depth_script(release, tmp_path, capsys):
    from murre.core.cli import run

    mod = _predict_depth_script()
    work, images, names = _scene(tmp_path)
    scene = str(tmp_path / "scene")
    args = [scene, f"model.checkpoint={release}", "--image-dir", str(images), "model.num_inference_steps=1",
            "model.ensemble_size=1", "model.processing_resolution=0", "model.dtype=fp32", "model.device=cpu",
            "progress=false"]
    assert run(mod.main, args) == 0
    assert all((work / "depth" / f"{n}.npy").is_file() for n in names)
    assert not (work / "depth" / "a.png.uncertainty.npy").exists()  # ensemble of 1: no uncertainty
    assert "predicted 3 view(s), skipped 0" in capsys.readouterr().out
    assert run(mod.main, args + ["--names", "c.png", "a.png", "force=[depth]"]) == 0  # key=value after --names too
    assert "predicted 2 view(s), skipped 0" in capsys.readouterr().out
    # bad input: one line on stderr and exit code 2 (no SfM run exited 1, issue 25), nothing predicted
    for extra, needle in (([f"model.checkpoint={release}", "--image-dir", str(images), "--names", "zzz.png"],
                           "unknown view names: zzz.png"),
                          ([f"model.checkpoint={release}"], "no finished SfM run"),  # no --image-dir: SfM's images
                          (["--image-dir", str(images), "model.checkpoint=null"], "model.checkpoint is not set"),
                          ([f"model.checkpoint={release}", "model.ensemble_size=0"], "model.ensemble_size must be"),
                          # the checkpoint is checked before anything else (issue 17)
                          ([f"model.checkpoint={tmp_path}", "--image-dir", str(images)], "no model_index.json")):
        assert run(mod.main, [scene, *extra, "progress=false"]) == 2, extra
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and needle in err[0], err


def test_predict_depth_script_deprecated_flags(release, tmp_path, capsys):
    """The flags of the previous release still work for one release: each prints the key=value to use,
    and they mean what those keys mean (the same fingerprint: the rerun with keys skips every view)."""
    from murre.core.cli import run

    mod = _predict_depth_script()
    work, images, names = _scene(tmp_path)
    scene = str(tmp_path / "scene")
    old = [scene, "--checkpoint", str(release), "--image-dir", str(images), "--num-inference-steps", "1",
           "--ensemble-size", "2", "--processing-resolution", "0", "--dtype", "fp32", "--device", "cpu", "--quiet",
           "--max-resolution", "16", "--work-dir", str(work)]
    assert run(mod.main, old) == 0
    out = capsys.readouterr()
    assert "predicted 3 view(s), skipped 0" in out.out
    warnings = out.err.strip().splitlines()
    assert f"warning: --checkpoint is deprecated and will be removed in murre 0.2; use model.checkpoint='{release}'" \
        in warnings
    for want in ("use model.num_inference_steps=1", "use model.ensemble_size=2", "use model.dtype='fp32'",
                 "use progress=false", "use depth.max_resolution=16"):
        assert sum(want in w for w in warnings) == 1, (want, warnings)
    new = [scene, f"model.checkpoint={release}", "--image-dir", str(images), "model.num_inference_steps=1",
           "model.ensemble_size=2", "model.processing_resolution=0", "model.dtype=fp32", "model.device=cpu",
           "progress=false", "depth.max_resolution=16", f"work_dir={work}"]
    assert run(mod.main, new) == 0
    out = capsys.readouterr()
    assert "predicted 0 view(s), skipped 3" in out.out and "deprecated" not in out.err
    assert run(mod.main, old + ["--overwrite"]) == 0
    assert "predicted 3 view(s), skipped 0" in capsys.readouterr().out
    assert run(mod.main, [scene, "--checkpoint", str(release), "--image-dir", str(images), "--barrier-timeout-s", "0"]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == "error: depth.barrier_timeout_s must be > 0, got 0.0"


def test_model_config_yaml(release):

    from omegaconf import OmegaConf

    from murre.depth.predict import pipeline_from_config
    from murre.reconstruct import load_config

    cfg = load_config(["scene=/x", f"model.checkpoint={release}", "model.dtype=fp32", "model.ensemble_size=2"]).model
    p, kwargs = pipeline_from_config(OmegaConf.to_container(cfg, resolve=True))
    assert isinstance(p, MurrePipeline) and kwargs == {"ensemble_size": 2, "match_input_resolution": True}
    with pytest.raises(ValueError, match=r"unknown config key\(s\) model\.foo"):  # the typed schema's message
        pipeline_from_config({"checkpoint": str(release), "foo": 1})
    with pytest.raises(ValueError, match=r"model\.num_inference_steps must be at most 1000"):  # the scheduler's limit
        pipeline_from_config({"checkpoint": str(release), "num_inference_steps": 100000})


# scripts/bench_inference.py (ours against the release-style reference, tiny models) is tested in a child
# process by tests/test_bench_scripts.py: its main() sets process-wide state (threads, flushed denormals).


def test_keep_text_encoder_round_trip(release, tmp_path):
    p = MurrePipeline.from_pretrained(release, device="cpu", dtype="fp32", keep_text_encoder=True)
    assert p.text_encoder is not None and p.tokenizer is not None
    p.save_pretrained(tmp_path / "with_text")
    assert (tmp_path / "with_text" / "text_encoder").is_dir()
    assert (tmp_path / "with_text" / "empty_text_embedding.safetensors").is_file()
    back = MurrePipeline.from_pretrained(tmp_path / "with_text", device="cpu", dtype="fp32")
    assert back.text_encoder is None
    torch.testing.assert_close(back.empty_text_embedding, p.empty_text_embedding)
