"""Images people would rather look at: colored depth, error maps, sparse points over an image, and the colour
bar (a CSS gradient and its value range) that goes with each."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from murre.core.atomic import atomic_write

__all__ = ["color_range", "colorize", "draw_points", "colormap_css", "save_rgb"]


def color_range(values: np.ndarray, valid: np.ndarray | None = None, vmin: float | None = None,
                vmax: float | None = None) -> tuple[float, float]:
    """The (low, high) values :func:`colorize` maps to the colormap's ends: P2 / P98 of the valid finite values
    unless given; (0, 1) when there is none."""
    v = np.asarray(values, np.float64)
    ok = np.isfinite(v) if valid is None else (np.asarray(valid, bool) & np.isfinite(v))
    if not ok.any():
        return (0.0 if vmin is None else float(vmin)), (1.0 if vmax is None else float(vmax))
    lo = float(np.percentile(v[ok], 2)) if vmin is None else float(vmin)
    hi = float(np.percentile(v[ok], 98)) if vmax is None else float(vmax)
    return lo, hi


def colorize(values: np.ndarray, valid: np.ndarray | None = None, vmin: float | None = None,
             vmax: float | None = None, cmap: str = "turbo", invalid_color=(0, 0, 0)) -> np.ndarray:
    """Map a float image to RGB uint8 (H, W, 3) with a matplotlib colormap; range from P2/P98 by default
    (:func:`color_range` gives it)."""
    from matplotlib import colormaps

    v = np.asarray(values, np.float64)
    ok = np.isfinite(v) if valid is None else (np.asarray(valid, bool) & np.isfinite(v))
    lo, hi = color_range(v, ok, vmin, vmax)
    n = np.clip((np.nan_to_num(v) - lo) / max(hi - lo, 1e-12), 0, 1)
    rgb = (colormaps[cmap](n)[..., :3] * 255).astype(np.uint8)
    rgb[~ok] = invalid_color
    return rgb


def colormap_css(cmap: str = "turbo", stops: int = 11) -> str:
    """``linear-gradient(to right, ...)`` of a matplotlib colormap (low on the left), for a colour bar."""
    from matplotlib import colormaps

    cm = colormaps[cmap]
    cols = []
    for i in range(stops):
        r, g, b = (np.asarray(cm(i / (stops - 1))[:3]) * 255).round().astype(int)
        cols.append(f"#{r:02x}{g:02x}{b:02x} {100 * i / (stops - 1):.0f}%")
    return "linear-gradient(to right, " + ", ".join(cols) + ")"


def draw_points(image: np.ndarray, u: np.ndarray, v: np.ndarray, values: np.ndarray, radius: int = 2,
                cmap: str = "turbo", vmin: float | None = None, vmax: float | None = None) -> np.ndarray:
    """Sparse points (COLMAP pixel convention) colored by value over an RGB image (dimmed); the colour range
    is ``vmin``/``vmax`` (default: the values' P2/P98, :func:`color_range`)."""
    import cv2

    out = (np.asarray(image, np.float32) * 0.5).astype(np.uint8).copy()
    if len(u) == 0:
        return out
    cols = colorize(np.asarray(values)[None, :], vmin=vmin, vmax=vmax, cmap=cmap)[0]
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
