"""The one memory reader: this process's peak and current resident set size and the memory still available,
for the training monitor, the estimates that refuse what cannot fit, and the benchmarks' peak-memory columns.

:func:`check_fits` is the refusal: an option whose allocation is estimated before it happens
(``evaluation.num_samples``, ``model.ensemble_size``, ...) is a one-line
:class:`~murre.core.errors.ConfigError` naming the option and the estimate when it exceeds
:func:`available_bytes`, rather than the kernel's OOM killer ending the run minutes later with no message.

Peak RSS is the kernel's high-water mark (``resource.getrusage``: ``ru_maxrss``, kilobytes on Linux, bytes on
macOS), of this process or of its waited-for children; the current RSS and the available memory come from
psutil (``MemAvailable`` on Linux: what can be allocated without swapping).
"""
from __future__ import annotations

import resource
import sys
from pathlib import Path

import psutil

from murre.core.errors import ConfigError

__all__ = ["peak_rss_bytes", "rss_bytes", "available_bytes", "check_fits", "format_bytes"]

_MAXRSS_UNIT = 1 if sys.platform == "darwin" else 1024  # ru_maxrss: bytes on macOS, kilobytes elsewhere


def peak_rss_bytes(children: bool = False) -> int:
    """The peak resident set size of this process (``children``: the largest of its terminated, waited-for
    children's, e.g. after ``subprocess.run``)."""
    who = resource.RUSAGE_CHILDREN if children else resource.RUSAGE_SELF
    return int(resource.getrusage(who).ru_maxrss) * _MAXRSS_UNIT


def rss_bytes() -> int:
    """The resident set size of this process now."""
    return int(psutil.Process().memory_info().rss)


def available_bytes() -> int:
    """Memory available to new allocations without swapping (Linux: ``MemAvailable``), lowered to what is left
    under a cgroup (v2 or v1) memory limit when one is set (a container's or a batch job's limit is where the
    OOM killer acts)."""
    avail = int(psutil.virtual_memory().available)
    for limit_file, usage_file in (("memory.max", "memory.current"),
                                   ("memory/memory.limit_in_bytes", "memory/memory.usage_in_bytes")):
        try:
            limit = Path("/sys/fs/cgroup", limit_file).read_text().strip()
            usage = int(Path("/sys/fs/cgroup", usage_file).read_text().strip())
        except (OSError, ValueError):
            continue
        if limit.isdigit() and int(limit) < 1 << 60:
            avail = min(avail, max(int(limit) - usage, 0))
    return avail


def format_bytes(n: float) -> str:
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{int(n)} bytes"


def check_fits(nbytes: float, option: str, what: str, available: int | None = None) -> None:
    """Raise :class:`ConfigError` ``"<option>: <what> needs about X GB of memory, only Y GB available"`` when
    ``nbytes`` (the caller's estimate of ``what``; a lower bound is fine) exceeds the available memory
    (``available``, default :func:`available_bytes`)."""
    avail = available_bytes() if available is None else int(available)
    if nbytes > avail:
        raise ConfigError(f"{option}: {what} needs about {format_bytes(nbytes)} of memory, only "
                          f"{format_bytes(avail)} available")
