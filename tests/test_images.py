"""One image decoder for training and inference (murre.scene.images.read_rgb).

Training used to read a 16-bit image as value / 65535 while inference rounded it to 8 bits first
(value / 257 -> uint8 -> / 255): the same file reached the model with different values.  Every path that
reads an image for training (dataset sources), inference (predict_scene's loader, the pipeline's input
conversion) and fusion colour must now give value / 65535, computed here in plain numpy.
"""
import json

import cv2
import numpy as np
import pytest
import torch

from murre.scene.images import read_rgb, to_uint8

H, W = 12, 16


def _rgb16(seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 65536, size=(H, W, 3), dtype=np.uint16)
    img[0, 0] = (1, 128, 65535)  # values 8 bits cannot hold (1/65535, 128/65535)
    return img


def _write16(path, rgb16) -> None:
    assert cv2.imwrite(str(path), np.ascontiguousarray(rgb16[..., ::-1]))  # OpenCV writes BGR


def _expected(rgb16) -> np.ndarray:
    return rgb16.astype(np.float64) / 65535.0


def test_read_rgb_keeps_16_bits(tmp_path):
    rgb16 = _rgb16()
    _write16(tmp_path / "a.png", rgb16)
    img = read_rgb(tmp_path / "a.png")
    assert img.dtype == np.float32 and img.shape == (H, W, 3)
    np.testing.assert_allclose(img, _expected(rgb16), rtol=0, atol=1e-7)
    assert img[0, 0, 0] > 0 and img[0, 0, 0] < 1 / 255  # not rounded to 8 bits


def test_read_rgb_8bit_gray_rgba_and_errors(tmp_path):
    rng = np.random.default_rng(1)
    rgb8 = rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
    assert cv2.imwrite(str(tmp_path / "c.png"), rgb8[..., ::-1])
    np.testing.assert_allclose(read_rgb(tmp_path / "c.png"), rgb8 / 255.0, rtol=0, atol=1e-7)
    g16 = rng.integers(0, 65536, size=(H, W), dtype=np.uint16)
    assert cv2.imwrite(str(tmp_path / "g.png"), g16)
    np.testing.assert_allclose(read_rgb(tmp_path / "g.png"), np.repeat(g16[..., None], 3, 2) / 65535.0, atol=1e-7)
    rgba = np.dstack([rgb8[..., ::-1], np.zeros((H, W), np.uint8)])  # alpha 0 must not darken the colour
    assert cv2.imwrite(str(tmp_path / "rgba.png"), rgba)
    np.testing.assert_allclose(read_rgb(tmp_path / "rgba.png"), rgb8 / 255.0, atol=1e-7)
    np.testing.assert_array_equal(to_uint8(read_rgb(tmp_path / "c.png")), rgb8)
    (tmp_path / "bad.png").write_bytes(b"not an image")
    with pytest.raises(ValueError, match="bad.png"):
        read_rgb(tmp_path / "bad.png")


def test_training_sources_read_16_bits(tmp_path):
    """SceneFolderSource and KenBurnsSource (the PNG-reading training sources) load value / 65535."""
    from murre.datasets.base import FrameRef
    from murre.datasets.kenburns import KenBurnsSource
    from murre.datasets.scene_folder import SceneFolderSource

    rgb16 = _rgb16(2)
    scene = tmp_path / "scenes" / "s0"
    (scene / "images").mkdir(parents=True)
    _write16(scene / "images" / "v.png", rgb16)
    src = SceneFolderSource(tmp_path / "scenes", scenes=["s0"], require_points=False)
    np.testing.assert_allclose(src.load_image(FrameRef("s0", "v.png")), _expected(rgb16), atol=1e-7)

    seq = tmp_path / "kb" / "demo-flying"
    seq.mkdir(parents=True)
    _write16(seq / "00001-tl-image.png", rgb16)
    (seq / "00001-meta.json").write_text(json.dumps({"intSample": 1, "fltFov": 65.0}))
    kb = KenBurnsSource(tmp_path / "kb", tmp_path / "prep", sequences=["demo-flying"], views=("tl",))
    np.testing.assert_allclose(kb.load_image(FrameRef("demo-flying", "00001-tl-image.png")), _expected(rgb16),
                               atol=1e-7)


def test_inference_reads_16_bits(tmp_path, monkeypatch):
    """predict_scene hands the pipeline value / 65535, and the pipeline's input conversion keeps it."""
    from murre.depth.model.tiny import build_tiny_pipeline
    from murre.depth.pipeline import image_to_tensor
    from murre.depth.predict import predict_scene
    from murre.depth.sparse import ViewPoints, save_view_points, sparse_path

    rgb16 = _rgb16(3)
    (tmp_path / "images").mkdir()
    _write16(tmp_path / "images" / "v.png", rgb16)
    vp = ViewPoints("v.png", W, H, np.array([3.5, 8.0]), np.array([4.0, 6.5]), np.array([1.0, 2.0]),
                    np.zeros(2), np.full(2, 3), np.arange(2))
    save_view_points(vp, sparse_path(tmp_path / "work", "v.png"))
    pipe = build_tiny_pipeline()
    seen = []

    class Stop(Exception):
        pass

    def spy(images, points, **kw):
        seen.extend(images)
        raise Stop

    monkeypatch.setattr(pipe, "predict_views", spy)
    with pytest.raises(Stop):
        predict_scene(pipe, tmp_path / "work", tmp_path / "images", ["v.png"], progress=False)
    assert len(seen) == 1
    np.testing.assert_allclose(seen[0], _expected(rgb16), rtol=0, atol=1e-7)
    t = image_to_tensor(seen[0])
    np.testing.assert_allclose(t.permute(1, 2, 0).numpy(), _expected(rgb16), rtol=0, atol=1e-7)
    assert t.dtype == torch.float32


def test_fusion_colour_reads_16_bits(tmp_path):
    from murre.fusion.views import FusionView

    rgb16 = _rgb16(4)
    _write16(tmp_path / "v.png", rgb16)
    fv = FusionView("v.png", W, H, np.eye(3), np.eye(4)[:3], tmp_path / "v.npy", image_path=tmp_path / "v.png")
    np.testing.assert_allclose(fv.load_color(W, H), _expected(rgb16), atol=1e-7)
