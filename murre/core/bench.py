"""Shared helpers of the benchmarks (``murre/<stage>/bench.py``, ``scripts/bench_*.py``): the machine line
(CPU model, SIMD level, cores, load), the measured fp32 peak, work rates and markdown tables.

    from murre.core.bench import machine_line, fp32_peak_gflops, print_table
    print(machine_line())                      # CPU: AMD EPYC (AVX2 only: ...), 2 cores, load 1.52 1.20 0.90
    peak = fp32_peak_gflops()                  # measured once per process (a large matmul and a conv)
    print_table([{"stage": "tsdf", "s": 1.2}], ["stage", "s"])

A stage's "work" is what it computes on: FLOPs for the networks (torch's ``FlopCounterMode``), pixels,
points or voxels for the rest; its rate is work / seconds, and for the networks the fraction of the peak
says how far the stage is from what this CPU can do.
"""
from __future__ import annotations

import functools
import math
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

__all__ = ["read_cpuinfo", "markdown_table", "load_text", "cpu_model", "cpu_flags", "simd_level", "load_average",
           "machine_line", "PeakFlops", "measure_fp32_peak", "fp32_peak_gflops", "rate", "si", "format_table",
           "print_table", "timed"]

CPUINFO = Path("/proc/cpuinfo")


def read_cpuinfo(path: Path | str = CPUINFO) -> tuple[str | None, frozenset[str] | None]:
    """The ``model name`` and the feature flags (``flags``, or ARM's ``Features``) of a ``/proc/cpuinfo``-style
    file; None for what it lacks (or when it cannot be read)."""
    model, flags = None, None
    try:
        for line in Path(path).read_text().splitlines():
            key, _, val = line.partition(":")
            key = key.strip()
            if key == "model name" and model is None:
                model = val.strip()
            elif key in ("flags", "Features") and flags is None:
                flags = frozenset(val.split())
            if model is not None and flags is not None:
                break
    except OSError:
        pass
    return model, flags


def _cpuinfo() -> tuple[str | None, frozenset[str]]:
    model, flags = read_cpuinfo(CPUINFO)
    return model, flags or frozenset()


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; ``platform.processor()`` elsewhere)."""
    return _cpuinfo()[0] or platform.processor() or "unknown CPU"


def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags (``/proc/cpuinfo``; empty where there is none)."""
    return _cpuinfo()[1]


def simd_level(flags: frozenset[str] | set[str] | None = None) -> str:
    """``AMX``, ``AVX-512``, ``AVX2 only`` or ``no AVX2``, with what is missing, e.g. ``AVX2 only (no AVX-512,
    no AMX)``."""
    f = cpu_flags() if flags is None else flags
    if "amx_tile" in f:
        return "AVX-512 + AMX" + (" (AMX-BF16)" if "amx_bf16" in f else "")
    if "avx512f" in f:
        return "AVX-512 (no AMX)"
    if "avx2" in f:
        return "AVX2 only (no AVX-512, no AMX)"
    return "no AVX2" if f else "SIMD unknown"


def load_average() -> tuple[float, float, float] | None:
    """The 1, 5 and 15 minute load averages (None where the OS has none)."""
    try:
        return os.getloadavg()
    except (AttributeError, OSError):
        return None


def machine_line() -> str:
    """One line naming the machine a figure comes from: CPU model, SIMD level, cores, load now."""
    load = load_average()
    ld = "load n/a" if load is None else "load " + " ".join(f"{x:.2f}" for x in load)
    return f"CPU: {cpu_model()}, {simd_level()}, {os.cpu_count()} cores, {ld}"


@dataclass(frozen=True)
class PeakFlops:
    matmul_gflops: float  # fp32 GEMM, best of the repeats
    conv_gflops: float  # fp32 3x3 convolution, best of the repeats (nan when not measured)
    threads: int

    @property
    def gflops(self) -> float:
        """The higher of the two: what a network's rate is compared with."""
        return max(x for x in (self.matmul_gflops, self.conv_gflops) if not math.isnan(x))

    def describe(self) -> str:
        conv = "n/a" if math.isnan(self.conv_gflops) else f"{self.conv_gflops:.1f}"
        return (f"measured fp32 peak {self.gflops:.1f} GFLOP/s ({self.threads} threads; matmul "
                f"{self.matmul_gflops:.1f}, 3x3 conv {conv})")


def _best_rate(fn: Callable[[], object], flops: float, seconds: float, min_repeats: int = 3) -> float:
    fn()  # warm-up (allocations, oneDNN primitive creation)
    best, spent, n = math.inf, 0.0, 0
    while n < min_repeats or spent < seconds:
        t0 = time.perf_counter()
        fn()
        dt = time.perf_counter() - t0
        best, spent, n = min(best, dt), spent + dt, n + 1
    return flops / best / 1e9


@functools.lru_cache(maxsize=4)
def measure_fp32_peak(size: int = 2048, seconds: float = 1.0, conv: bool = True) -> PeakFlops:
    """This machine's achievable fp32 rate, measured (cached per process: once per run): an ``size`` x ``size``
    matmul and a 3x3 convolution (256 -> 256 channels on 64x64; scaled down with ``size``), each repeated
    for about ``seconds`` on torch's threads, best run kept."""
    import torch

    with torch.no_grad():
        a = torch.randn(size, size)
        b = torch.randn(size, size)
        mm = _best_rate(lambda: torch.mm(a, b), 2.0 * size ** 3, seconds)
        cv = float("nan")
        if conv:
            c = max(16, min(256, size // 8))
            hw = max(8, min(64, size // 32))
            x = torch.randn(1, c, hw, hw)
            w = torch.randn(c, c, 3, 3)
            cv = _best_rate(lambda: torch.nn.functional.conv2d(x, w, padding=1), 2.0 * c * c * 9 * hw * hw, seconds)
    return PeakFlops(mm, cv, torch.get_num_threads())


def fp32_peak_gflops(size: int = 2048, seconds: float = 1.0) -> float:
    """The measured fp32 peak in GFLOP/s (see :func:`measure_fp32_peak`)."""
    return measure_fp32_peak(size, seconds).gflops


def rate(work: float, seconds: float) -> float:
    """work / seconds (nan when either is unknown or the time is zero)."""
    if seconds is None or work is None or not seconds > 0 or math.isnan(work):
        return float("nan")
    return float(work) / float(seconds)


def si(value: float | None, unit: str = "", digits: int = 3) -> str:
    """``value`` with an SI prefix: ``si(3.07e7, "px")`` -> ``30.7 Mpx``; ``-`` for None / nan."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    v = float(value)
    for div, p in ((1e12, "T"), (1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(v) >= div:
            return f"{v / div:.{digits}g} {p}{unit}"
    return f"{v:.{digits}g} {unit}".rstrip()


def _cell(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if math.isnan(v):
            return "-"
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


def format_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str], title: str | None = None) -> str:
    """A markdown table of ``rows`` (mappings; a missing key prints ``-``) with ``columns`` in that order.
    Floats get 3 significant digits (integers of 1000 and more in full); strings print as they are."""
    lines = [title] if title else []
    lines.append("| " + " | ".join(columns) + " |")
    lines.append("|" + "---|" * len(columns))
    for r in rows:
        lines.append("| " + " | ".join(_cell(r.get(c)) for c in columns) + " |")
    return "\n".join(lines)


def print_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str], title: str | None = None) -> None:
    """Print :func:`format_table` (flushed: benchmarks are watched while they run)."""
    print(format_table(rows, columns, title), flush=True)


def timed(fn: Callable[[], Any]) -> tuple[float, Any]:
    """(seconds, result) of one call."""
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def load_text() -> str:
    """The 1/5/15-minute load averages as ``"1.52 / 1.20 / 0.90"`` (``"unknown"`` where the OS has none)."""
    load = load_average()
    return "unknown" if load is None else " / ".join(f"{x:.2f}" for x in load)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence]) -> str:
    """A GitHub-markdown table of pre-formatted cells (``str`` of each)."""
    lines = ["| " + " | ".join(str(h) for h in header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)
