"""The one memory reader: how much memory this process may still allocate, and a check that refuses, in one
line naming the option, what cannot fit *before* it is allocated (rather than the kernel's OOM killer ending
the run minutes later with no message).

    available_bytes()                       -> int: available memory now (psutil when installed, else the OS)
    check_fits(nbytes, option, what)        -> None, or ConfigError: "<option>: <what> needs about X GB of
                                               memory, only Y GB available"

Callers estimate ``nbytes`` from the sizes they are about to allocate (a lower bound is fine: what is refused
then surely does not fit)."""
from __future__ import annotations

import os
import resource

from murre.core.errors import ConfigError

__all__ = ["available_bytes", "check_fits", "format_bytes"]


def _cgroup_limit() -> int | None:
    """The memory limit of this process's cgroup (v2, then v1) minus what it uses, when one is set."""
    for limit_path, usage_path in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                                   ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                                    "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            with open(limit_path) as f:
                raw = f.read().strip()
            if raw == "max":
                return None
            limit = int(raw)
            with open(usage_path) as f:
                used = int(f.read().strip())
        except (OSError, ValueError):
            continue
        if limit >= 1 << 60:  # v1's "no limit"
            return None
        return max(0, limit - used)
    return None


def _rlimit_bytes() -> int | None:
    """The address-space limit (``ulimit -v``) when one is set."""
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    return None if soft in (resource.RLIM_INFINITY, -1) else int(soft)


def available_bytes() -> int:
    """Memory available to this process now, in bytes: the system's available memory (psutil's
    ``virtual_memory().available`` when psutil is installed, else ``os.sysconf``'s available pages), capped by
    the cgroup's remaining limit and ``ulimit -v`` when those are set."""
    try:
        import psutil  # lazy: optional dependency

        avail = int(psutil.virtual_memory().available)
    except ImportError:
        try:
            avail = int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
        except (ValueError, OSError, AttributeError):  # pragma: no cover - not POSIX
            avail = 1 << 62
    for cap in (_cgroup_limit(), _rlimit_bytes()):
        if cap is not None:
            avail = min(avail, cap)
    return avail


def format_bytes(n: float) -> str:
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{int(n)} bytes"


def check_fits(nbytes: float, option: str, what: str, available: int | None = None) -> None:
    """Raise :class:`ConfigError` naming ``option`` when ``nbytes`` (the estimate of ``what``) exceeds the
    available memory (``available``, default :func:`available_bytes`)."""
    avail = available_bytes() if available is None else int(available)
    if nbytes > avail:
        raise ConfigError(f"{option}: {what} needs about {format_bytes(nbytes)} of memory, only "
                          f"{format_bytes(avail)} available")
