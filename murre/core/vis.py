"""Images people would rather look at: colored depth, error maps, sparse points over an image."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from murre.core.atomic import atomic_write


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


    path = Path(path)

    def write(tmp: str) -> None:
        if not cv2.imwrite(tmp, cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)):
            raise OSError(f"{path}: cannot write image")
    return atomic_write(path, write)
