"""Images people would rather look at: colored depth, error maps, sparse points over an image."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def colorize(values: np.ndarray, valid: np.ndarray | None = None, vmin: float | None = None,
             vmax: float | None = None, cmap: str = "turbo", invalid_color=(0, 0, 0)) -> np.ndarray:
    """Map a float image to RGB uint8 (H, W, 3) with a matplotlib colormap; range from P2/P98 by default."""
    from matplotlib import colormaps

    v = np.asarray(values, np.float64)
    ok = np.isfinite(v) if valid is None else (np.asarray(valid, bool) & np.isfinite(v))
    if ok.any():
        lo = np.percentile(v[ok], 2) if vmin is None else vmin
        hi = np.percentile(v[ok], 98) if vmax is None else vmax
    else:
        lo, hi = 0.0, 1.0
    n = np.clip((np.nan_to_num(v) - lo) / max(hi - lo, 1e-12), 0, 1)
    rgb = (colormaps[cmap](n)[..., :3] * 255).astype(np.uint8)
    rgb[~ok] = invalid_color
    return rgb


def draw_points(image: np.ndarray, u: np.ndarray, v: np.ndarray, values: np.ndarray, radius: int = 2,
                cmap: str = "turbo") -> np.ndarray:
    """Sparse points (COLMAP pixel convention) colored by value over an RGB image (dimmed)."""
    import cv2

    out = (np.asarray(image, np.float32) * 0.5).astype(np.uint8).copy()
    if len(u) == 0:
        return out
    cols = colorize(np.asarray(values)[None, :])[0]
    for x, y, c in zip(np.asarray(u) - 0.5, np.asarray(v) - 0.5, cols):
        cv2.circle(out, (int(round(x)), int(round(y))), radius, tuple(int(a) for a in c), -1, lineType=cv2.LINE_AA)
    return out


def save_rgb(path: Path | str, rgb: np.ndarray) -> Path:
    """Write an RGB uint8 image atomically (PNG/JPEG by extension)."""
    import cv2

    from murre.io.atomic import atomic_write

    path = Path(path)

    def write(tmp: str) -> None:
        if not cv2.imwrite(tmp, cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)):
            raise OSError(f"{path}: cannot write image")
    return atomic_write(path, write)


_JPEG_MAGIC = b"\xff\xd8\xff"


def verify_image(path: Path | str) -> None:
    """Raise ``ValueError`` naming the file when it cannot be read (permissions) or is a truncated JPEG.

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
    """Read an image as RGB uint8 (H, W, 3) on the pixel grid COLMAP sees.

    EXIF orientation is ignored (``cv2.IMREAD_IGNORE_ORIENTATION``: COLMAP does not apply it either);
    grayscale is replicated to 3 channels, alpha is dropped, 16-bit images are scaled to 8 bits.
    Raises ``ValueError`` naming the file when it cannot be decoded.
    """
    import cv2

    path = Path(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None or img.size == 0:
        raise ValueError(f"{path}: cannot decode image (missing, corrupt or unsupported format)")
    if img.dtype == np.uint16:
        img = (img.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
    elif img.dtype != np.uint8:
        f = img.astype(np.float32)
        hi = float(np.nanmax(f)) if f.size else 1.0
        img = np.clip(f / (hi if hi > 1.0 else 1.0) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    if img.shape[2] == 1:
        return np.repeat(img, 3, axis=2)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
