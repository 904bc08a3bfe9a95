"""Writing EXR fixtures in the published formats, with the ``OpenEXR`` bindings (test-only)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

PIXEL_DTYPES = {"HALF": np.float16, "FLOAT": np.float32, "UINT": np.uint32}


def write_exr(path: Path | str, channels: dict[str, np.ndarray] | np.ndarray, compression: str = "ZIP",
              pixel_type: str = "FLOAT") -> Path:
    """A scanline EXR with these channels (an array alone is channel ``Z``), each stored as ``pixel_type``
    (HALF / FLOAT / UINT) with ``compression`` (NONE, RLE, ZIPS, ZIP, PIZ, PXR24, B44, DWAA, ...)."""
    import OpenEXR

    if isinstance(channels, np.ndarray):
        channels = {"Z": channels}
    dt = PIXEL_DTYPES[pixel_type]
    comp = "NO" if compression == "NONE" else compression
    header = {"compression": getattr(OpenEXR, f"{comp}_COMPRESSION"), "type": OpenEXR.scanlineimage}
    data = {name: np.ascontiguousarray(np.asarray(a).astype(dt)) for name, a in channels.items()}
    OpenEXR.File(header, data).write(str(path))
    return Path(path)
