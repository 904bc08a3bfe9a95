"""Helpers shared by the stages' benchmarks (``murre/<stage>/bench.py``): the CPU a figure was measured on,
the machine's load beside it, and the tables they print."""
from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import Sequence

__all__ = ["cpu_description", "load_average", "markdown_table"]


def cpu_description() -> str:
    """``<model> (<ISA>), <n> CPUs``; the ISA names AMX, AVX-512 or AVX2 only, from /proc/cpuinfo's flags."""
    model, flags = platform.processor() or "unknown CPU", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
            elif line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    isa = "AMX" if "amx_tile" in flags else "no AMX"
    isa += ", AVX-512" if "avx512f" in flags else (", AVX2 only" if "avx2" in flags else ", no AVX2")
    return f"{model} ({isa}), {os.cpu_count()} CPUs"


def load_average() -> str:
    """The 1/5/15-minute load averages, ``"1.52 / 1.20 / 0.90"`` (``"unknown"`` where the OS has none)."""
    try:
        return " / ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "unknown"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence]) -> str:
    """A GitHub-markdown table; cells are written with ``str`` (format them before)."""
    lines = ["| " + " | ".join(str(h) for h in header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)
