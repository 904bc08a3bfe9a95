"""murre.depth.model: conv_in expansion, UNet construction, latent codec, empty embedding, loading errors."""
from __future__ import annotations

import json

import pytest
import torch

from murre.depth.model import codec
from murre.depth.model.loading import CheckpointError, build_unet_from_sd, load_murre_parts
from murre.depth.model.runtime import cpu_has_amx_bf16, default_channels_last, resolve_dtype
from murre.depth.model.text import EMBEDDING_FILE, encode_empty_prompt, load_empty_embedding, save_empty_embedding
from murre.depth.model.tiny import build_tiny_text_encoder, build_tiny_tokenizer, build_tiny_unet, build_tiny_vae, save_tiny_release, save_tiny_stable_diffusion
from murre.depth.model.unet import check_unet, expand_conv_in, input_layout

pytestmark = pytest.mark.usefixtures("one_thread")


def test_input_layout_order_and_counts():
    lay = input_layout(4)
    assert (lay.image, lay.dense, lay.distance, lay.noisy) == (slice(0, 4), slice(4, 8), slice(8, 9), slice(9, 13))
    assert lay.in_channels == 13 and lay.condition_channels == 9
    assert input_layout(8).in_channels == 25
    with pytest.raises(ValueError):
        input_layout(0)


def test_expand_conv_in_copies_rescales_and_zero_inits_distance():
    torch.manual_seed(0)
    conv = torch.nn.Conv2d(4, 16, 3, padding=1)
    lay = input_layout(4)
    new = expand_conv_in(conv, lay)
    assert new.in_channels == 13 and new.out_channels == 16 and new.padding == conv.padding
    for sl in lay.latent_slices:
        torch.testing.assert_close(new.weight[:, sl], conv.weight / 3)
    assert torch.count_nonzero(new.weight[:, lay.distance]) == 0
    torch.testing.assert_close(new.bias, conv.bias)
    # Equal latents in the three groups (any distance map) reproduce the pretrained activation.
    z = torch.randn(2, 4, 9, 11)
    x = torch.cat([z, z, torch.rand(2, 1, 9, 11) * 5, z], 1)
    torch.testing.assert_close(new(x), conv(z), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="4"):
        expand_conv_in(torch.nn.Conv2d(13, 16, 3), lay)


def test_build_unet_from_sd_keeps_other_weights(tmp_path):
    sd = build_tiny_unet(0, in_channels=4)
    ref = {k: v.clone() for k, v in sd.state_dict().items()}
    unet = build_unet_from_sd(sd)
    assert unet.config.in_channels == 13 and unet.conv_in.in_channels == 13
    check_unet(unet, 4)
    new = unet.state_dict()
    assert set(new) == set(ref)
    for k, v in ref.items():
        if not k.startswith("conv_in."):
            assert torch.equal(new[k], v), k
    unet.save_pretrained(tmp_path / "unet", safe_serialization=True)
    from diffusers import UNet2DConditionModel
    back = UNet2DConditionModel.from_pretrained(tmp_path / "unet", use_safetensors=True, local_files_only=True)
    assert back.conv_in.in_channels == 13
    with pytest.raises(ValueError, match="already"):
        build_unet_from_sd(unet)


def test_build_unet_from_sd_folder(tmp_path):
    save_tiny_stable_diffusion(tmp_path / "sd")
    unet = build_unet_from_sd(tmp_path / "sd")
    assert unet.conv_in.in_channels == 13


def test_check_unet_names_the_problem():
    with pytest.raises(ValueError, match="conv_in has 4 input channels.*13.*from_stable_diffusion"):
        check_unet(build_tiny_unet(0, in_channels=4), 4)


@pytest.fixture(scope="module")
def vae():
    return build_tiny_vae(0)


def test_codec_conventions(vae):
    g = torch.Generator().manual_seed(0)
    img = torch.rand(2, 3, 8, 12, generator=g) * 2 - 1
    lat = codec.encode_image(vae, img)
    assert lat.shape == (2, 4, 4, 6) and lat.dtype == torch.float32
    with torch.no_grad():
        mean = vae.encode(img).latent_dist.mean
    torch.testing.assert_close(lat, mean * 0.18215)  # mean (not a sample) x scaling factor
    torch.testing.assert_close(codec.encode_image(vae, img), lat)  # deterministic
    n = torch.rand(2, 1, 8, 12, generator=g)
    torch.testing.assert_close(codec.encode_depth(vae, n), codec.encode_image(vae, (2 * n - 1).repeat(1, 3, 1, 1)))
    dec = codec.decode_depth(vae, lat)
    assert dec.shape == (2, 1, 8, 12) and dec.min() >= 0 and dec.max() <= 1
    with torch.no_grad():
        raw = vae.decode(lat / 0.18215).sample
    torch.testing.assert_close(dec, (raw.mean(1, keepdim=True).clamp(-1, 1) + 1) / 2)
    assert codec.vae_scale_factor(vae) == 2


def test_empty_embedding_round_trip(tmp_path):
    emb = encode_empty_prompt(build_tiny_tokenizer(tmp_path / "tok"), build_tiny_text_encoder(0))
    assert emb.shape == (1, 2, 32) and emb.dtype == torch.float32  # start + end tokens, unpadded
    save_empty_embedding(emb, tmp_path)
    torch.testing.assert_close(load_empty_embedding(tmp_path), emb)
    assert load_empty_embedding(tmp_path / "tok") is None
    from safetensors.torch import save_file
    save_file({"other": emb}, str(tmp_path / EMBEDDING_FILE))
    with pytest.raises(ValueError, match="empty_text_embedding"):
        load_empty_embedding(tmp_path)


def test_runtime_dtype_choice():
    cpu = torch.device("cpu")
    assert resolve_dtype("fp32", cpu) == torch.float32
    assert resolve_dtype(torch.bfloat16, cpu) == torch.bfloat16
    assert resolve_dtype("auto", cpu) == (torch.bfloat16 if cpu_has_amx_bf16() else torch.float32)
    assert default_channels_last(cpu, torch.float16) is False  # per-CPU choices: tests/test_runtime.py
    with pytest.raises(ValueError, match="unknown dtype"):
        resolve_dtype("fp8", cpu)


# ---------------------------------------------------------------- loading errors
def test_missing_and_wrong_folders(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_murre_parts(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="no model_index.json"):
        load_murre_parts(tmp_path / "empty")
    save_tiny_stable_diffusion(tmp_path / "sd")
    with pytest.raises(CheckpointError, match="from_stable_diffusion"):
        load_murre_parts(tmp_path / "sd")
    other = tmp_path / "other"
    other.mkdir()
    (other / "model_index.json").write_text(json.dumps({"_class_name": "FooPipeline"}))
    with pytest.raises(CheckpointError, match="'FooPipeline', expected 'MurrePipeline'"):
        load_murre_parts(other)


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    return save_tiny_release(tmp_path_factory.mktemp("ckpt") / "release")


def _copy(src, dst):
    import shutil
    shutil.copytree(src, dst)
    return dst


def test_missing_component_and_bin_weights(release, tmp_path):
    import shutil
    bad = _copy(release, tmp_path / "novae")
    shutil.rmtree(bad / "vae")
    with pytest.raises(CheckpointError, match="missing vae/ folder"):
        load_murre_parts(bad)
    binonly = _copy(release, tmp_path / "bin")
    st = binonly / "unet" / "diffusion_pytorch_model.safetensors"
    st.rename(binonly / "unet" / "diffusion_pytorch_model.bin")
    with pytest.raises(CheckpointError, match=r"only pickle \(.bin\) weights, refused"):
        load_murre_parts(binonly)
    notext = _copy(release, tmp_path / "notext")
    shutil.rmtree(notext / "tokenizer")
    with pytest.raises(CheckpointError, match="no stored empty-prompt embedding and no tokenizer/"):
        load_murre_parts(notext)


def test_wrong_conv_in_channels(tmp_path):
    save_tiny_release(tmp_path / "four", unet_in_channels=4)
    with pytest.raises(CheckpointError, match="in_channels=4, a Murre UNet needs 13"):
        load_murre_parts(tmp_path / "four")
    # A config that claims 13 but weights of a 4-channel conv_in: caught when loading the weights.
    save_tiny_release(tmp_path / "lie", unet_in_channels=4)
    cfg_path = tmp_path / "lie" / "unet" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["in_channels"] = 13
    cfg_path.write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="unet: cannot load UNet2DConditionModel.*conv_in.weight"):
        load_murre_parts(tmp_path / "lie")


def test_release_layout_loads(release):
    parts = load_murre_parts(release)
    assert parts.unet.conv_in.in_channels == 13
    assert parts.empty_text_embedding is None and parts.text_encoder is not None
    assert type(parts.scheduler).__name__ == "DDIMScheduler"
