"""Reading OpenEXR depth maps (3D Ken Burns ships its depth as EXR) through the ``OpenEXR`` bindings.

The OpenCV wheel this project pins is built without OpenEXR; the Academy Software Foundation's ``OpenEXR``
package reads every compression (NONE, RLE, ZIPS, ZIP, PIZ, PXR24, B44, DWA, ...), scanline and tiled
files.  Channels keep their stored type (HALF -> float16, FLOAT -> float32, UINT -> uint32), one
``(H, W)`` array per channel name (R, G, B stay separate).  Every problem raises :class:`ExrError`
with one line naming the file.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["ExrError", "read_exr", "read_exr_channel", "DEPTH_CHANNEL_NAMES"]

DEPTH_CHANNEL_NAMES = ("Z", "Y", "R", "depth", "Depth", "distance", "V")


class ExrError(ValueError):
    """An EXR file is missing, malformed or unreadable (one line naming the file)."""


def _first_line(e: BaseException) -> str:
    s = str(e).strip()
    return s.splitlines()[0] if s else type(e).__name__


def read_exr(path: Path | str) -> dict[str, np.ndarray]:
    """All channels of the first part of an EXR file as ``{name: (H, W) array}`` (float16/float32/uint32)."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise ExrError(f"{path}: file not found")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            chans = {name: np.ascontiguousarray(c.pixels) for name, c in f.channels().items()}
    except (RuntimeError, ValueError, OSError) as e:
        raise ExrError(f"{path}: cannot read EXR ({_first_line(e)})") from None
    if not chans:
        raise ExrError(f"{path}: EXR file has no channels")
    for name, a in chans.items():
        if a.ndim != 2:
            raise ExrError(f"{path}: channel {name!r} has shape {a.shape}, expected (H, W)")
    return chans


def read_exr_channel(path: Path | str, channel: str | None = None) -> np.ndarray:
    """One channel as float32 (H, W): ``channel`` if given, else the first of Z / Y / R / depth / the
    only channel."""
    chans = read_exr(path)
    if channel is not None:
        if channel not in chans:
            raise ExrError(f"{path}: no channel {channel!r} (channels: {sorted(chans)})")
        return chans[channel].astype(np.float32)
    for name in DEPTH_CHANNEL_NAMES:
        if name in chans:
            return chans[name].astype(np.float32)
    if len(chans) == 1:
        return next(iter(chans.values())).astype(np.float32)
    raise ExrError(f"{path}: cannot tell which channel is depth (channels: {sorted(chans)})")
