"""murre.core.memory against what Linux itself reports (/proc/self/status, /proc/meminfo)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from murre.core import memory

pytestmark = pytest.mark.skipif(not Path("/proc/self/status").is_file(), reason="reads Linux's /proc")


def _proc_kb(path: str, field: str) -> int:
    for line in Path(path).read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024
    raise KeyError(field)


def test_peak_and_current_rss_are_the_kernels():
    block = np.ones(64 * 2 ** 20 // 8)  # 64 MiB, touched
    rss, vmrss = memory.rss_bytes(), _proc_kb("/proc/self/status", "VmRSS")
    peak, hwm = memory.peak_rss_bytes(), _proc_kb("/proc/self/status", "VmHWM")  # (read after: peak >= rss)
    assert abs(peak - hwm) <= 4 * 2 ** 20 and abs(rss - vmrss) <= 4 * 2 ** 20, (peak, hwm, rss, vmrss)
    assert peak + 4 * 2 ** 20 >= rss >= block.nbytes  # (the kernel's RSS counters are synced in batches)
    del block


def _cgroup_left() -> float:
    """What a cgroup (v2) memory limit leaves, read here from the files directly; inf without a limit."""
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        usage = int(Path("/sys/fs/cgroup/memory.current").read_text())
    except (OSError, ValueError):
        return float("inf")
    return float(int(limit) - usage) if limit.isdigit() else float("inf")


def test_available_memory_is_memavailable():
    """MemAvailable, or what the cgroup's memory limit leaves when that is less."""
    got, want = memory.available_bytes(), min(_proc_kb("/proc/meminfo", "MemAvailable"), _cgroup_left())
    assert abs(got - want) <= 0.05 * want + 64 * 2 ** 20, (got, want)  # other processes allocate meanwhile


def test_peak_rss_of_children():
    before = memory.peak_rss_bytes(children=True)
    subprocess.run([sys.executable, "-c", "b = bytearray(96 * 2 ** 20)"], check=True)  # zero-filled: touched
    assert memory.peak_rss_bytes(children=True) >= max(before, 96 * 2 ** 20)
