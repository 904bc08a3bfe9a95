"""A learned detector-free matcher (kornia's LoFTR) for known cameras, from local weights only.

``sfm.matcher=loftr`` runs on the same code path as ``sfm.matcher=dense``: the same pairs of neighbouring
views, correspondences on a fixed keypoint grid of each anchor image (LoFTR's own coarse grid: its matches
in image0 lie on the 8-pixel cells of the coarse feature map), the same database writer and the same
known-pose verification and triangulation.  The weights come from the folder (or file) the user names in
``sfm.loftr.weights``; nothing is ever downloaded.  kornia is an optional dependency (``pip install kornia``).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from murre.scene import SceneError
from murre.sfm.correspondences import PairMatches

WEIGHT_SUFFIXES = (".ckpt", ".pth", ".pt", ".safetensors")
COARSE_STRIDE = 8  # LoFTR's coarse feature map is 1/8 of the input


class LearnedMatcherError(SceneError):
    """The learned matcher cannot be loaded (one-line message)."""


@dataclass
class LoftrOptions:
    weights: str | None = None  # local folder (or file) with LoFTR weights (a state dict); never downloaded
    max_image_size: int = 640  # longest side the images are resized to for matching
    min_confidence: float = 0.2  # matches below this coarse score are dropped
    device: str = "cpu"

    def validate(self) -> None:
        if self.max_image_size < 64:
            raise ValueError("sfm.loftr.max_image_size must be >= 64")
        if not 0 <= self.min_confidence <= 1:
            raise ValueError("sfm.loftr.min_confidence must be in [0, 1]")


def find_weights(path: Path | str) -> Path:
    """The weight file in ``path`` (a file, or a folder holding one; with several, the one named *loftr*)."""
    p = Path(path).expanduser()
    if p.is_file():
        return p
    if not p.is_dir():
        raise LearnedMatcherError(f"{p}: sfm.loftr.weights does not exist (a local folder or file with LoFTR "
                                  f"weights; nothing is downloaded)")
    files = sorted(f for f in p.iterdir() if f.is_file() and f.suffix in WEIGHT_SUFFIXES)
    if len(files) > 1:
        named = [f for f in files if "loftr" in f.name.lower()]
        files = named if named else files
    if not files:
        raise LearnedMatcherError(f"{p}: no LoFTR weight file ({', '.join(WEIGHT_SUFFIXES)}) in this folder")
    if len(files) > 1:
        raise LearnedMatcherError(f"{p}: several weight files ({', '.join(f.name for f in files)}); "
                                  f"name one in sfm.loftr.weights")
    return files[0]


def _state_dict(path: Path) -> dict:
    import torch

    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            sd = load_file(str(path))
        else:
            sd = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file is reported the same way
        raise LearnedMatcherError(f"{path}: cannot read LoFTR weights ({type(e).__name__}: "
                                  f"{str(e).splitlines()[0] if str(e) else 'unreadable'})") from None
    if isinstance(sd, dict) and isinstance(sd.get("state_dict"), dict):
        sd = sd["state_dict"]
    if not isinstance(sd, dict):
        raise LearnedMatcherError(f"{path}: not a state dict")
    return sd


def check_loftr(opts: LoftrOptions):
    """(weight file, kornia's LoFTR class), or a one-line LearnedMatcherError; cheap (nothing is loaded)."""
    if not opts.weights:
        raise LearnedMatcherError("sfm.matcher=loftr needs sfm.loftr.weights: a local folder with LoFTR weights "
                                  "(nothing is downloaded)")
    path = find_weights(opts.weights)
    try:
        from kornia.feature import LoFTR
    except ImportError:
        raise LearnedMatcherError("sfm.matcher=loftr needs kornia, which is not installed (pip install kornia)") \
            from None
    return path, LoFTR


def load_loftr(opts: LoftrOptions):
    """kornia's LoFTR with the weights of ``opts.weights``, in eval mode."""
    path, LoFTR = check_loftr(opts)
    model = LoFTR(pretrained=None)
    try:
        model.load_state_dict(_state_dict(path))
    except RuntimeError as e:
        raise LearnedMatcherError(f"{path}: these are not LoFTR weights ({str(e).splitlines()[0]})") from None
    return model.eval().to(opts.device)


def _resized(img: np.ndarray, max_size: int) -> tuple[np.ndarray, float, float]:
    import cv2

    h, w = img.shape
    s = min(1.0, max_size / max(h, w))
    nw, nh = max(COARSE_STRIDE, int(round(w * s))), max(COARSE_STRIDE, int(round(h * s)))
    out = img if (nw, nh) == (w, h) else cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA)
    return out, nw / w, nh / h


def loftr_grid(width: int, height: int, max_size: int) -> tuple[np.ndarray, int, float, float]:
    """LoFTR's coarse grid of an image in original COLMAP pixel coordinates: (G, 2), columns, sx, sy.

    Matches in image0 lie at 8 * (column, row) of the resized image (kornia's convention: already COLMAP's,
    pixel centres at +0.5), i.e. at 8 * (column, row) / (sx, sy) in the original image."""
    s = min(1.0, max_size / max(height, width))
    nw, nh = max(COARSE_STRIDE, int(round(width * s))), max(COARSE_STRIDE, int(round(height * s)))
    sx, sy = nw / width, nh / height
    cols, rows = nw // COARSE_STRIDE, nh // COARSE_STRIDE
    gx, gy = np.meshgrid(np.arange(cols) * COARSE_STRIDE / sx, np.arange(rows) * COARSE_STRIDE / sy)
    return np.stack([gx.ravel(), gy.ravel()], 1).astype(np.float32), cols, sx, sy


def loftr_match(model, img0: np.ndarray, img1: np.ndarray, opts: LoftrOptions,
                ) -> tuple[np.ndarray, np.ndarray]:
    """Matches of one pair: (indices into image0's :func:`loftr_grid`, positions in image1 (original px))."""
    import torch

    r0, sx0, sy0 = _resized(img0, opts.max_image_size)
    r1, sx1, sy1 = _resized(img1, opts.max_image_size)
    t = [torch.from_numpy(np.ascontiguousarray(r, np.float32) / 255.0)[None, None].to(opts.device) for r in (r0, r1)]
    with torch.inference_mode():
        out = model({"image0": t[0], "image1": t[1]})
    k0 = out["keypoints0"].detach().cpu().double().numpy().reshape(-1, 2)
    k1 = out["keypoints1"].detach().cpu().double().numpy().reshape(-1, 2)
    conf = out["confidence"].detach().cpu().double().numpy().reshape(-1)
    cols, rows = r0.shape[1] // COARSE_STRIDE, r0.shape[0] // COARSE_STRIDE
    c = np.rint(k0 / COARSE_STRIDE).astype(np.int64)
    ok = (conf >= opts.min_confidence) & (c[:, 0] >= 0) & (c[:, 0] < cols) & (c[:, 1] >= 0) & (c[:, 1] < rows)
    ok &= np.abs(k0 - c * COARSE_STRIDE).max(axis=1) < 0.5  # on the coarse grid (kornia's contract)
    xy1 = k1[ok] / np.array([sx1, sy1])
    idx = c[ok, 1] * cols + c[ok, 0]
    h1, w1 = img1.shape
    inside = (xy1[:, 0] >= 0) & (xy1[:, 0] < w1) & (xy1[:, 1] >= 0) & (xy1[:, 1] < h1)
    idx, xy1 = idx[inside], xy1[inside]
    idx, first = np.unique(idx, return_index=True)  # one match per grid keypoint
    return idx, xy1[first].astype(np.float32)


def learned_pair_matches(rec, pairs: list[tuple[int, int]], opts: LoftrOptions, read_gray: Callable,
                         log: Callable[[str], None] = print) -> tuple[dict[int, np.ndarray], list[PairMatches], dict]:
    """LoFTR correspondences for ``pairs`` (indices into the sorted image ids): (grids, PairMatches, stats)."""
    model = load_loftr(opts)
    ids = sorted(rec.images)
    cams = [rec.cameras[rec.images[i].camera_id] for i in ids]
    grids = {ids[k]: loftr_grid(c.width, c.height, opts.max_image_size)[0] for k, c in enumerate(cams)}
    log(f"[sfm] LoFTR on {len(pairs)} view pairs")
    out = []
    for a, b in pairs:
        idx, xy = loftr_match(model, read_gray(a), read_gray(b), opts)
        out.append(PairMatches(ids[a], ids[b], idx, xy))
    return grids, out, {"pairs": len(pairs), "pairs_unmatched": sum(len(p.grid_index) == 0 for p in out)}
