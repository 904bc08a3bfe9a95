"""The released checkpoint's conventions, checked from outside (method.md sections 4, 5 and 7).

A tiny checkpoint in the release's folder layout (text_encoder/ + tokenizer/, no stored embedding) is
loaded with ``MurrePipeline.from_pretrained``; the UNet's input is captured with a forward hook and
compared, channel by channel, with values this file computes itself from the formulas -- numpy and scipy
for the conditioning (percentiles, inverse-distance weights, a 5x5 chamfer distance by Dijkstra), and
diffusers / transformers models loaded straight from the folder for the VAE, the DDIM loop and the text
encoder -- never with ``murre.depth.conditioning`` or the pipeline's own helpers.
"""
from __future__ import annotations

import json
import logging
import math

import numpy as np
import pytest
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from murre import MurrePipeline
from murre.depth.align import AlignmentWarning
from murre.depth.model.loading import CheckpointError
from murre.depth.model.text import EMBEDDING_FILE, encode_empty_prompt, save_empty_embedding
from murre.depth.model.tiny import save_tiny_release, save_tiny_stable_diffusion

H, W = 16, 20  # a multiple of the tiny model's pad multiple (4): no padding
STEPS = 2


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    return save_tiny_release(tmp_path_factory.mktemp("release") / "murre")


@pytest.fixture(scope="module")
def models(release):
    """The folder's components, loaded with diffusers / transformers directly."""
    from diffusers import AutoencoderKL, DDIMScheduler, UNet2DConditionModel
    from transformers import CLIPTextModel, CLIPTokenizer

    return {
        "unet": UNet2DConditionModel.from_pretrained(str(release / "unet")).eval(),
        "vae": AutoencoderKL.from_pretrained(str(release / "vae")).eval(),
        "scheduler_config": json.loads((release / "scheduler" / "scheduler_config.json").read_text()),
        "text_encoder": CLIPTextModel.from_pretrained(str(release / "text_encoder")).eval(),
        "tokenizer": CLIPTokenizer.from_pretrained(str(release / "tokenizer")),
        "DDIMScheduler": DDIMScheduler,
    }


@pytest.fixture(scope="module")
def pipe(release):
    return MurrePipeline.from_pretrained(release, device="cpu", dtype="fp32")


# ---------------------------------------------------------------------------------------------- references
def expected_embedding(models) -> torch.Tensor:
    """method.md 5: the text encoder's last hidden state over exactly [start token, end token]."""
    tok = models["tokenizer"]
    ids = torch.tensor([[tok.convert_tokens_to_ids("<|startoftext|>"), tok.convert_tokens_to_ids("<|endoftext|>")]])
    with torch.no_grad():
        return models["text_encoder"](ids)[0]


def chamfer_5x5(valid: np.ndarray) -> np.ndarray:
    """Distance to the nearest valid pixel along 5x5-mask steps: 1 (axial), 1.4 (diagonal), 2.1969 (knight),
    the weights of OpenCV's DIST_L2 / 5x5 transform, by multi-source Dijkstra over the pixel graph."""
    h, w = valid.shape
    idx = np.arange(h * w).reshape(h, w)
    rows, cols, wts = [], [], []
    for dy, dx, c in ((0, 1, 1.0), (1, 0, 1.0), (1, 1, 1.4), (1, -1, 1.4),
                      (1, 2, 2.1969), (2, 1, 2.1969), (1, -2, 2.1969), (2, -1, 2.1969)):
        y0, y1, x0, x1 = max(0, -dy), min(h, h - dy), max(0, -dx), min(w, w - dx)
        a, b = idx[y0:y1, x0:x1].ravel(), idx[y0 + dy:y1 + dy, x0 + dx:x1 + dx].ravel()
        rows += [a, b]
        cols += [b, a]
        wts += [np.full(a.size, c)] * 2
    graph = coo_matrix((np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))), shape=(h * w, h * w))
    return dijkstra(graph.tocsr(), indices=np.flatnonzero(valid), min_only=True).reshape(h, w)


def expected_conditioning(points: list[tuple[int, int, float]]):
    """method.md 4 for a view whose kept points are at most k = 3 (every pixel uses all of them): the range
    from every point's depth, n = (clip(d) - d_min) / (d_max - d_min) over the whole map, points with
    n <= 0 empty, inverse-distance mean of the kept points elsewhere, chamfer distance / diagonal x 10."""
    depth = np.zeros((H, W))
    for x, y, z in points:
        depth[y, x] = z
    z = np.array([p[2] for p in points], np.float64)
    d_min, d_max = 0.8 * np.percentile(z, 2), 1.2 * np.percentile(z, 98)
    n = (np.clip(depth, d_min, d_max) - d_min) / (d_max - d_min)
    kept = n > 0
    assert 1 <= kept.sum() <= 3
    ky, kx = np.nonzero(kept)
    gy, gx = np.mgrid[0:H, 0:W]
    dist = np.hypot(gx[..., None] - kx, gy[..., None] - ky)  # (H, W, kept)
    with np.errstate(divide="ignore"):
        w = 1.0 / dist
    dense = np.where(kept, n, (w * n[ky, kx]).sum(-1) / np.where(kept, 1.0, w.sum(-1)))
    distance = chamfer_5x5(kept) / math.hypot(H, W) * 10.0
    return {"depth": depth, "d_min": d_min, "d_max": d_max, "n": n, "kept": kept, "dense": dense,
            "distance": distance}


def image_of(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)


def expected_unet_conditions(models, image: np.ndarray, dense: np.ndarray, distance: np.ndarray) -> torch.Tensor:
    """method.md 5: image latent (4) | densified-depth latent (4) | distance at latent size, nearest (1)."""
    vae = models["vae"]
    sf = vae.config.scaling_factor
    img = torch.from_numpy(image.astype(np.float32) / 255.0).permute(2, 0, 1)[None] * 2.0 - 1.0
    dep = torch.from_numpy((2.0 * dense - 1.0).astype(np.float32))[None, None].repeat(1, 3, 1, 1)
    with torch.no_grad():
        img_lat = vae.encode(img).latent_dist.mean * sf
        dep_lat = vae.encode(dep).latent_dist.mean * sf
    f = H // img_lat.shape[-2]  # the VAE's down-sampling; nearest picks pixel f * i
    dist = torch.from_numpy(distance[::f, ::f].astype(np.float32))[None, None]
    return torch.cat([img_lat, dep_lat, dist], 1)[0]


def expected_members(models, cond: torch.Tensor, noise: torch.Tensor, emb: torch.Tensor) -> np.ndarray:
    """The DDIM loop of diffusers on the concatenated input, then decode: mean of 3 channels, clip, (x+1)/2."""
    sched = models["DDIMScheduler"].from_config(models["scheduler_config"])
    sched.set_timesteps(STEPS)
    unet, vae = models["unet"], models["vae"]
    E = noise.shape[0]
    lat = noise.clone() * sched.init_noise_sigma
    with torch.no_grad():
        for t in sched.timesteps:
            x = torch.cat([cond[None].expand(E, -1, -1, -1), sched.scale_model_input(lat, t)], 1)
            eps = unet(x, t, encoder_hidden_states=emb.expand(E, -1, -1)).sample
            lat = sched.step(eps, t, lat).prev_sample
        img = vae.decode(lat / vae.config.scaling_factor).sample
    return ((img.mean(1).clamp(-1, 1) + 1) / 2).numpy().astype(np.float64)  # (E, H, W)


class UNetSpy:
    """Records the input of every UNet call (a forward pre-hook)."""

    def __init__(self, unet):
        self.calls = []
        self._h = unet.register_forward_pre_hook(self._hook, with_kwargs=True)

    def _hook(self, module, args, kwargs):
        self.calls.append((args[0].detach().clone(), kwargs["encoder_hidden_states"].detach().clone()))

    def close(self):
        self._h.remove()


def run(pipe, image, sparse, noise, **kw):
    spy = UNetSpy(pipe.unet)
    try:
        out = pipe(image, sparse, num_inference_steps=STEPS, ensemble_size=noise.shape[0], processing_resolution=0,
                   latents=noise, show_progress_bar=False, **kw)
    finally:
        spy.close()
    return out, spy.calls


def sparse_map(points) -> np.ndarray:
    sp = np.zeros((H, W), np.float32)
    for x, y, z in points:
        sp[y, x] = z
    return sp


def noise_for(pipe, E: int, seed: int) -> torch.Tensor:
    return torch.randn(pipe.latent_shape(H, W, E, 0), generator=torch.Generator().manual_seed(seed))


# ---------------------------------------------------------------------------------------------- embedding
def test_empty_prompt_is_start_and_end_token_tiny(release, models, pipe):
    tok = models["tokenizer"]
    seen = []
    h = models["text_encoder"].register_forward_pre_hook(lambda m, a: seen.append(a[0].clone()))
    try:
        emb = encode_empty_prompt(tok, models["text_encoder"])
    finally:
        h.remove()
    vocab = json.loads((release / "tokenizer" / "vocab.json").read_text())
    assert seen[0].tolist() == [[vocab["<|startoftext|>"], vocab["<|endoftext|>"]]] == [[0, 1]]
    assert tok.model_max_length == 8  # the padded form would have had 8 tokens
    assert emb.shape == (1, 2, 32)
    torch.testing.assert_close(emb, expected_embedding(models))
    # what the released layout loads, and what from_stable_diffusion computes
    torch.testing.assert_close(pipe.empty_text_embedding, expected_embedding(models))


def test_from_stable_diffusion_embedding_is_unpadded(tmp_path):
    from transformers import CLIPTextModel, CLIPTokenizer

    sd = save_tiny_stable_diffusion(tmp_path / "sd2")
    p = MurrePipeline.from_stable_diffusion(sd)
    te = CLIPTextModel.from_pretrained(str(sd / "text_encoder")).eval()
    tok = CLIPTokenizer.from_pretrained(str(sd / "tokenizer"))
    with torch.no_grad():
        expect = te(torch.tensor([[tok.bos_token_id, tok.eos_token_id]]))[0]
    torch.testing.assert_close(p.empty_text_embedding, expect)


def _bytes_to_unicode() -> list[str]:
    """GPT-2 / CLIP byte symbols in vocabulary order: printable bytes as themselves, the rest from U+0100."""
    keep = list(range(ord("!"), ord("~") + 1)) + list(range(0xA1, 0xAC + 1)) + list(range(0xAE, 0xFF + 1))
    out, extra = {}, 0
    for b in range(256):
        if b in keep:
            out[b] = chr(b)
        else:
            out[b] = chr(256 + extra)
            extra += 1
    return [out[b] for b in keep] + [out[b] for b in range(256) if b not in keep]


def test_empty_prompt_with_the_sd2_tokenizer_configuration(tmp_path):
    """SD2's tokenizer (stabilityai/stable-diffusion-2*/tokenizer): CLIP BPE, 49,408 ids, '<|startoftext|>' =
    49406, '<|endoftext|>' = 49407, pad_token '!' (id 0, so a padded prompt ends in zeros), model_max_length 77,
    lower case.  The vocabulary below has CLIP's layout -- 256 byte symbols, their end-of-word forms, then
    merge entries, then the two special tokens -- with stand-in merges (the real ones cannot be downloaded)."""
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer

    symbols = _bytes_to_unicode()
    assert symbols[0] == "!"
    tokens = symbols + [s + "</w>" for s in symbols]
    merges = ["d e", "de p", "dep t", "dept h</w>"]
    tokens += ["de", "dep", "dept", "depth</w>"]
    tokens += [f"zz{i}zz</w>" for i in range(49406 - len(tokens))]  # stand-ins for the other merge results
    tokens += ["<|startoftext|>", "<|endoftext|>"]
    assert len(tokens) == 49408
    folder = tmp_path / "tokenizer"
    folder.mkdir()
    (folder / "vocab.json").write_text(json.dumps({t: i for i, t in enumerate(tokens)}))
    (folder / "merges.txt").write_text("#version: 0.2\n" + "\n".join(merges) + "\n")
    (folder / "tokenizer_config.json").write_text(json.dumps({
        "tokenizer_class": "CLIPTokenizer", "bos_token": "<|startoftext|>", "eos_token": "<|endoftext|>",
        "unk_token": "<|endoftext|>", "pad_token": "!", "model_max_length": 77, "do_lower_case": True,
        "add_prefix_space": False, "errors": "replace"}))
    tok = CLIPTokenizer.from_pretrained(str(folder))
    assert (tok.bos_token_id, tok.eos_token_id, tok.pad_token_id) == (49406, 49407, 0)
    padded = tok("", padding="max_length", max_length=77, truncation=True).input_ids
    assert padded == [49406, 49407] + [0] * 75  # what the padded embedding was made of
    # SD2's text encoder config (OpenCLIP ViT-H/14 text tower), one layer instead of 23 to stay small
    te = CLIPTextModel(CLIPTextConfig(vocab_size=49408, hidden_size=1024, intermediate_size=4096,
                                      num_hidden_layers=1, num_attention_heads=16, max_position_embeddings=77,
                                      hidden_act="gelu", projection_dim=1024)).eval()
    seen = []
    h = te.register_forward_pre_hook(lambda m, a: seen.append(a[0].clone()))
    try:
        emb = encode_empty_prompt(tok, te)
    finally:
        h.remove()
    assert seen[0].tolist() == [[49406, 49407]]
    assert emb.shape == (1, 2, 1024)
    with torch.no_grad():
        torch.testing.assert_close(emb, te(torch.tensor([[49406, 49407]]))[0])


def _padded_embedding(models) -> torch.Tensor:
    tok = models["tokenizer"]
    ids = tok("", padding="max_length", max_length=tok.model_max_length, return_tensors="pt").input_ids
    with torch.no_grad():
        return models["text_encoder"](ids)[0]


def test_padded_stored_embedding_is_recomputed_from_the_text_encoder(tmp_path, models, caplog):
    folder = save_tiny_release(tmp_path / "old")
    save_empty_embedding(_padded_embedding(models), folder)  # what murre wrote before the fix
    with caplog.at_level(logging.WARNING, logger="murre.depth.model.loading"):
        p = MurrePipeline.from_pretrained(folder, device="cpu", dtype="fp32")
    assert p.empty_text_embedding.shape == (1, 2, 32)
    torch.testing.assert_close(p.empty_text_embedding, expected_embedding(models))
    assert any(EMBEDDING_FILE in r.getMessage() and "8-token" in r.getMessage() for r in caplog.records)


def test_padded_stored_embedding_without_text_encoder_is_refused(tmp_path, models, pipe):
    pipe.save_pretrained(tmp_path / "saved")  # no text_encoder/ tokenizer/
    save_empty_embedding(_padded_embedding(models), tmp_path / "saved")
    with pytest.raises(CheckpointError) as e:
        MurrePipeline.from_pretrained(tmp_path / "saved", device="cpu", dtype="fp32")
    msg = str(e.value)
    assert "\n" not in msg and str(tmp_path / "saved" / EMBEDDING_FILE) in msg
    assert "8-token" in msg and "text_encoder/" in msg and "tokenizer/" in msg


def test_export_refuses_a_padded_training_checkpoint():
    from murre.training.export import pipeline_from_checkpoint

    ckpt = {"murre": {"empty_text_embedding": torch.zeros(1, 77, 1024)}, "state_dict": {}}
    with pytest.raises(ValueError, match="77 tokens, not the unpadded 2"):
        pipeline_from_checkpoint(ckpt)


# ---------------------------------------------------------------------------------------------- UNet input
THREE = [(3, 2, 2.0), (14, 5, 3.5), (8, 12, 5.0)]  # (x, y, depth): exactly k = 3 points, no tie possible


def _check_unet_input(calls, models, image, ref, noise):
    cond = expected_unet_conditions(models, image, ref["dense"], ref["distance"])
    x, emb = calls[0]
    E = noise.shape[0]
    assert x.shape == (E, 13, H // 2, W // 2) and len(calls) == STEPS
    for c, name in enumerate(["image latent"] * 4 + ["dense latent"] * 4 + ["distance"]):
        for e in range(E):
            torch.testing.assert_close(x[e, c], cond[c], atol=2e-5, rtol=0, msg=f"channel {c} ({name}), member {e}")
    for c in range(9, 13):  # noisy depth latent: the initial noise (DDIM: init_noise_sigma 1, no input scaling)
        torch.testing.assert_close(x[:, c], noise[:, c - 9], atol=0, rtol=0)
    for x_later, _ in calls[1:]:  # the condition is the same at every step
        torch.testing.assert_close(x_later[:, :9], x[:, :9], atol=0, rtol=0)
    assert emb.shape == (E, 2, 32)
    for e in range(E):
        torch.testing.assert_close(emb[e], expected_embedding(models)[0])
    return cond


def test_three_points_unet_input_and_depth(pipe, models):
    ref = expected_conditioning(THREE)
    assert ref["kept"].sum() == 3  # nothing dropped
    image, noise = image_of(0), noise_for(pipe, 3, seed=0)
    out, calls = run(pipe, image, sparse_map(THREE), noise, alignment="none")
    cond = _check_unet_input(calls, models, image, ref, noise)
    # final depth: DDIM + decode (diffusers), median of the members, clip [0, 1], de-normalise (method.md 7)
    members = expected_members(models, cond, noise, expected_embedding(models))
    med = np.clip(np.median(members, 0), 0.0, 1.0)
    np.testing.assert_allclose(out.depth_normalized, med, atol=2e-5)
    depth = med * (ref["d_max"] - ref["d_min"]) + ref["d_min"]
    np.testing.assert_allclose(out.depth, depth, atol=2e-5 * (ref["d_max"] - ref["d_min"]))
    # RANSAC (the default) with fewer than 10 points: the defined fallback, a mean-ratio scale over the points
    with pytest.warns(AlignmentWarning, match="too few points"):
        aligned, _ = run(pipe, image, sparse_map(THREE), noise)
    ys, xs = [p[1] for p in THREE], [p[0] for p in THREE]
    scale = np.mean([p[2] for p in THREE]) / depth[ys, xs].mean()
    np.testing.assert_allclose(aligned.depth, depth * scale, rtol=1e-4)


NEAR = THREE + [(10, 8, 0.3)]  # a near outlier: 0.3 <= 0.8 x P2 = 0.8 x (0.3 + 0.06 x 1.7) = 0.3216


def test_near_outlier_is_dropped_from_unet_input(pipe, models):
    ref = expected_conditioning(NEAR)
    assert ref["kept"].sum() == 3 and not ref["kept"][8, 10] and ref["d_min"] > 0.3
    image, noise = image_of(1), noise_for(pipe, 3, seed=1)
    out, calls = run(pipe, image, sparse_map(NEAR), noise, alignment="none")
    cond = _check_unet_input(calls, models, image, ref, noise)
    assert cond[8, 4, 5] > 0  # the distance at the dropped point's pixel (8, 10) -> latent (4, 5)
    members = expected_members(models, cond, noise, expected_embedding(models))
    med = np.clip(np.median(members, 0), 0.0, 1.0)
    depth = med * (ref["d_max"] - ref["d_min"]) + ref["d_min"]
    np.testing.assert_allclose(out.depth, depth, atol=2e-5 * (ref["d_max"] - ref["d_min"]))
    # alignment targets are the raw sparse depth (method.md 7): the dropped point is one of them
    assert out.alignment.num_points == 4
    with pytest.warns(AlignmentWarning):
        aligned, _ = run(pipe, image, sparse_map(NEAR), noise)
    ys, xs = [p[1] for p in NEAR], [p[0] for p in NEAR]
    scale = np.mean([p[2] for p in NEAR]) / depth[ys, xs].mean()
    np.testing.assert_allclose(aligned.depth, depth * scale, rtol=1e-4)


def test_keep_near_outliers_option_keeps_the_point_at_zero(pipe, models):
    image, noise = image_of(1), noise_for(pipe, 1, seed=1)
    pipe.register_to_config(keep_near_outliers=True)
    try:
        _, calls = run(pipe, image, sparse_map(NEAR), noise, alignment="none")
    finally:
        pipe.register_to_config(keep_near_outliers=False)
    x = calls[0][0]
    assert x[0, 8, 4, 5] == 0  # a valid point: distance 0 at its pixel
    ref = expected_conditioning(NEAR)
    cond = expected_unet_conditions(models, image, ref["dense"], ref["distance"])
    assert not torch.allclose(x[0, 4:9], cond[4:9], atol=1e-3)  # another conditioning than the release's


# ---------------------------------------------------------------------------------------------- even ensemble
def test_even_ensemble_median_is_the_mean_of_the_middle_pair(pipe, models):
    """Documented difference: the release's torch.median takes the lower middle member of an even
    ensemble; murre averages the two middle members (numpy's median)."""
    ref = expected_conditioning(THREE)
    image, noise = image_of(2), noise_for(pipe, 4, seed=2)
    out, calls = run(pipe, image, sparse_map(THREE), noise, alignment="none")
    cond = _check_unet_input(calls, models, image, ref, noise)
    members = expected_members(models, cond, noise, expected_embedding(models))
    s = np.sort(members, 0)
    middle_mean = np.clip(0.5 * (s[1] + s[2]), 0, 1)
    lower_middle = np.clip(torch.median(torch.from_numpy(members), 0).values.numpy(), 0, 1)
    np.testing.assert_allclose(lower_middle, np.clip(s[1], 0, 1), atol=0)  # torch.median: the lower one
    np.testing.assert_allclose(out.depth_normalized, middle_mean, atol=2e-5)
    assert np.abs(out.depth_normalized - lower_middle).max() > 1e-4  # the two conventions do differ here
