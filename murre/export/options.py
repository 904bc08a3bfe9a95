"""The export's options (a schema: ``scripts/export.py WORK format=F key=value ...`` overrides its fields) and
its one-line error."""
from __future__ import annotations

import math
from dataclasses import dataclass

from murre.core.errors import UsageError

__all__ = ["ExportError", "ExportOptions", "FORMATS", "IMAGE_MODES", "POINT_SOURCES", "available_memory",
           "BYTES_PER_POINT"]

FORMATS = ("nerfstudio", "colmap", "depth")
IMAGE_MODES = ("copy", "relative", "link", "none")
POINT_SOURCES = ("auto", "mesh", "points", "sfm")
#: bytes per exported point the memory check counts: Python's peak allocations grow by 190 B (nerfstudio) and
#: 235 B (colmap) per point from 100k to 400k points on the 6-view test scene (tracemalloc); pycolmap's own
#: C++ points and tracks, which tracemalloc does not see, come on top, hence the margin
BYTES_PER_POINT = 600


class ExportError(UsageError):
    """An export cannot be written (one line naming the file or the option)."""


def available_memory() -> int | None:
    """Bytes the kernel says a new allocation can get (``MemAvailable``), or None where it does not say."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _gb(n: float) -> str:
    return f"{n / 2 ** 30:.1f} GB" if n >= 2 ** 30 else f"{n / 2 ** 20:.0f} MB"


@dataclass
class ExportOptions:
    frame: str = "sfm"  # sfm | metric: the frame (and units) of poses, points and depth
    points: str = "auto"  # auto (mesh > points > sfm) | mesh | points | sfm: source of the 3D points
    num_points: int = 100_000  # points sampled on the mesh (points/sfm sources: all points, subsampled to this)
    # copy (portable: real files, hard links where the file system allows) | relative (relative symlinks) |
    # link (absolute symlinks) | none (transforms.json points at the work folder's images)
    images: str = "copy"
    gt_unit_m: float = 1.0  # metres per ground-truth unit (DTU: 0.001)
    metric_scale: float | None = None  # metres per SfM unit, overriding the GT transform (R = I, t = 0)
    track_tolerance: float = 0.01  # COLMAP tracks: relative depth agreement for a point to be seen by a view
    gs_depth: bool = True  # colmap: 3DGS-ready inverse depth (depths/*.png) + sparse/0/depth_params.json
    seed: int = 0

    def validate(self) -> None:
        if self.frame not in ("sfm", "metric"):
            raise ExportError(f"frame must be sfm or metric, got {self.frame!r}")
        if self.points not in POINT_SOURCES:
            raise ExportError(f"points must be one of {', '.join(POINT_SOURCES)}, got {self.points!r}")
        if self.images not in IMAGE_MODES:
            raise ExportError(f"images must be one of {', '.join(IMAGE_MODES)}, got {self.images!r}")
        if isinstance(self.num_points, bool) or not isinstance(self.num_points, int) or self.num_points < 1:
            raise ExportError(f"num_points must be an integer >= 1, got {self.num_points!r}")
        for key in ("gt_unit_m", "metric_scale", "track_tolerance"):
            v = getattr(self, key)
            if v is None and key == "metric_scale":
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not v > 0:
                raise ExportError(f"{key} must be a finite number > 0, got {v!r}")
        if not self.track_tolerance < 1:
            raise ExportError(f"track_tolerance is a relative depth difference and must be < 1, got {self.track_tolerance!r}")
        need = self.num_points * BYTES_PER_POINT
        free = available_memory()
        if free is not None and need > 0.8 * free:
            raise ExportError(f"num_points={self.num_points} needs about {_gb(need)} of memory, {_gb(free)} is "
                              f"available: use fewer points")
