"""Reading images: the one decoder that training, inference, fusion and reports share.

:func:`read_rgb` returns float32 RGB in [0, 1] at the file's full precision (8-bit / 255, 16-bit / 65535),
so a 16-bit image reaches the model with the same values whether it comes through a training dataset or
through ``predict``/``reconstruct``.  :func:`to_uint8` is for display only.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["read_rgb", "to_uint8", "verify_image"]

_JPEG_MAGIC = b"\xff\xd8\xff"


def verify_image(path: Path | str) -> None:
    """Raise ``ValueError`` naming ``path`` when the file cannot be read or is a truncated JPEG.

    OpenCV decodes a truncated JPEG without an error: libjpeg fills the missing rows with grey and prints a
    warning that names no file.  A JPEG (by content, whatever its extension) is therefore decoded once
    with Pillow, which reports the truncation (at 1/8 scale where the file allows: the entropy-coded data
    is read in full either way).  Other formats are left to the decoder (OpenCV refuses truncated PNGs).
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(3)
    except OSError as e:
        raise ValueError(f"{path}: cannot read image ({e.strerror or type(e).__name__})") from None
    if head != _JPEG_MAGIC:
        return
    from PIL import Image

    try:
        with Image.open(path) as im:
            im.draft(im.mode, (max(1, im.size[0] // 8), max(1, im.size[1] // 8)))
            im.load()
    except OSError as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        if "truncated" in msg:
            raise ValueError(f"{path}: truncated JPEG (the file ends before the image data does; {msg})") from None
        raise ValueError(f"{path}: cannot decode JPEG ({msg})") from None


def read_rgb(path: Path | str) -> np.ndarray:
    """Read an image as (H, W, 3) float32 RGB in [0, 1] on the pixel grid COLMAP sees.

    8-bit values are divided by 255, 16-bit values by 65535 (no rounding to 8 bits); a float image is
    divided by its maximum when that exceeds 1, then clipped to [0, 1].  EXIF orientation is ignored
    (``cv2.IMREAD_IGNORE_ORIENTATION``: COLMAP does not apply it either); grayscale is replicated to
    3 channels, alpha is dropped.  Raises ``ValueError`` naming the file when it cannot be decoded.
    """
    import cv2

    path = Path(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None or img.size == 0:
        raise ValueError(f"{path}: cannot decode image (missing, corrupt or unsupported format)")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    elif img.shape[2] == 4:
        img = img[:, :, :3]
    elif img.shape[2] != 3:
        raise ValueError(f"{path}: unsupported image with {img.shape[2]} channels")
    rgb = np.ascontiguousarray(img[:, :, ::-1])
    if img.dtype == np.uint8:
        return rgb.astype(np.float32) / np.float32(255.0)
    if img.dtype == np.uint16:
        return rgb.astype(np.float32) / np.float32(65535.0)
    f = rgb.astype(np.float32)
    hi = float(np.nanmax(f)) if f.size else 1.0
    if hi > 1.0:
        f /= np.float32(hi)
    return np.clip(np.nan_to_num(f), 0.0, 1.0)


def to_uint8(rgb: np.ndarray) -> np.ndarray:
    """Float RGB in [0, 1] -> uint8 (rounded), for display and image files; uint8 passes through."""
    a = np.asarray(rgb)
    if a.dtype == np.uint8:
        return a
    return (np.clip(a.astype(np.float32), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
