"""Device, dtype and memory-format choices for running the depth model.

Defaults (``dtype="auto"``, ``channels_last=None``):

* CPU with AMX-BF16 (Intel Sapphire Rapids and later): bfloat16 weights and activations, channels-last
  memory format (measured on a 2-core AMX CPU, full-size SD2 UNet at 384x512: one step 3.5 s fp32,
  1.2 s bf16 + channels-last; VAE decoder 12.3 s -> 2.8 s);
* other CPUs (AVX-512 without AMX, AVX2 only): float32; the VAE channels-last, the UNet contiguous, the
  decoder one member at a time (the per-phase profile of ``scripts/bench_cpu_options.py``,
  docs/measurements/inference.md);
* CUDA: bfloat16 where the GPU supports it, else float16; contiguous;
* MPS: float16.

``"fp32"`` (or ``torch.float32``) is always selectable.
"""
from __future__ import annotations

import functools
import os
import platform
from dataclasses import dataclass

import torch

from murre.core.bench import read_cpuinfo

__all__ = ["CpuInfo", "detect_cpu", "cpu_has_amx_bf16", "resolve_device", "resolve_dtype", "default_channels_last",
           "default_compile", "default_decode_batch_size", "RuntimePlan", "runtime_plan", "DTYPE_NAMES"]

DTYPE_NAMES: dict[str, torch.dtype] = {
    "fp32": torch.float32, "float32": torch.float32,
    "fp16": torch.float16, "float16": torch.float16, "half": torch.float16,
    "bf16": torch.bfloat16, "bfloat16": torch.bfloat16,
}

# Per-CPU choices for float32, per module (measured with scripts/bench_cpu_options.py, per phase, on an AVX-512
# Xeon without AMX; the AVX2 path takes the same choices, not yet profiled separately:
# docs/measurements/inference.md).
UNET_CHANNELS_LAST_FP32_KINDS: tuple[str, ...] = ()
VAE_CHANNELS_LAST_FP32_KINDS: tuple[str, ...] = ("avx512", "avx2")
COMPILE_FP32_KINDS: tuple[str, ...] = ()
CPU_DECODE_BATCH_SIZE: dict[str, int] = {"avx512": 1, "avx2": 1}


# oneDNN ISA names ($ONEDNN_MAX_CPU_ISA / $DNNL_MAX_CPU_ISA) in increasing order; see oneDNN's docs.
_ONEDNN_ISAS = ("SSE41", "AVX", "AVX2", "AVX2_VNNI", "AVX2_VNNI_2", "AVX512_CORE", "AVX512_CORE_VNNI",
                "AVX512_CORE_BF16", "AVX10_1_512", "AVX512_CORE_FP16", "AVX512_CORE_AMX", "AVX10_1_512_AMX",
                "AVX512_CORE_AMX_FP16", "AVX10_1_512_AMX_FP16", "AVX10_2_512", "AVX10_2_512_AMX_2")


@dataclass(frozen=True)
class CpuInfo:
    """What the kernels can use on this CPU: its flags, as limited by the kernel libraries' settings.

    ``flags``: ``/proc/cpuinfo`` (or torch's probes where there is none); ``aten_capability``: the
    vectorised ATen kernels torch dispatches to (``torch.backends.cpu.get_cpu_capability()``, lowered by
    ``$ATEN_CPU_CAPABILITY``); ``onednn_max_isa``: ``$ONEDNN_MAX_CPU_ISA`` when set (oneDNN, which runs the
    convolutions and matrix products, then stays at or below it).
    """

    model: str = "unknown CPU"
    flags: frozenset = frozenset()
    aten_capability: str = "DEFAULT"
    onednn_max_isa: str | None = None

    def _onednn_allows(self, level: str) -> bool:
        isa = (self.onednn_max_isa or "ALL").upper()
        if isa in ("ALL", "DEFAULT", ""):
            return True
        if isa not in _ONEDNN_ISAS:
            return True  # oneDNN ignores values it does not know
        return _ONEDNN_ISAS.index(isa) >= _ONEDNN_ISAS.index(level)

    @property
    def amx_bf16(self) -> bool:
        """AMX-BF16 tiles usable by oneDNN (bf16 matrix products at several times the fp32 rate)."""
        return "amx_bf16" in self.flags and "amx_tile" in self.flags and self._onednn_allows("AVX512_CORE_AMX")

    @property
    def avx512_bf16(self) -> bool:
        return "avx512_bf16" in self.flags and self._onednn_allows("AVX512_CORE_BF16")

    @property
    def avx512(self) -> bool:
        return ("avx512f" in self.flags and "avx512bw" in self.flags and self._onednn_allows("AVX512_CORE")
                and self.aten_capability.upper() == "AVX512")

    @property
    def avx2(self) -> bool:
        return "avx2" in self.flags and self._onednn_allows("AVX2") and self.aten_capability.upper() in ("AVX2", "AVX512")

    @property
    def kind(self) -> str:
        """``amx`` | ``avx512`` | ``avx2`` | ``baseline``: the code path the model's kernels take here."""
        if self.amx_bf16:
            return "amx"
        if self.avx512:
            return "avx512"
        if self.avx2:
            return "avx2"
        return "baseline"

    def describe(self) -> str:
        """One line for benchmark tables, e.g. ``Intel(R) Xeon(R) ... | AVX-512, no AMX, no AVX512-BF16 | ...``."""
        has = lambda f: f in self.flags  # noqa: E731
        isa = ("AMX-BF16" if has("amx_bf16") else "no AMX") + (", AVX512-BF16" if has("avx512_bf16") else
                                                                ", no AVX512-BF16")
        top = "AVX-512" if has("avx512f") else "AVX2" if has("avx2") else "no AVX2"
        limits = [f"ATen kernels {self.aten_capability}"]
        if self.onednn_max_isa:
            limits.append(f"oneDNN max ISA {self.onednn_max_isa}")
        mkl = os.environ.get("MKL_ENABLE_INSTRUCTIONS")
        if mkl:
            limits.append(f"MKL {mkl}")
        return f"{self.model} | {top}, {isa} | {', '.join(limits)} | code path: {self.kind}"


CPUINFO_PATH = "/proc/cpuinfo"


def _cpuinfo_fields() -> tuple[str | None, set[str] | None]:
    model, flags = read_cpuinfo(CPUINFO_PATH)
    return model, None if flags is None else set(flags)


@functools.lru_cache(maxsize=1)
def detect_cpu() -> CpuInfo:
    """This machine's :class:`CpuInfo` (cached; ``detect_cpu.cache_clear()`` after changing the env vars)."""

    model, flags = _cpuinfo_fields()
    if flags is None:  # no /proc/cpuinfo (macOS, Windows): torch's own probes
        flags = set()
        probes = {"avx2": "_is_avx2_supported", "avx512f": "_is_avx512_supported",
                  "avx512_bf16": "_is_avx512_bf16_supported", "amx_tile": "_is_amx_tile_supported"}
        for flag, fn in probes.items():
            probe = getattr(torch.cpu, fn, None)
            if probe is not None and probe():
                flags.add(flag)
        if "avx512f" in flags:
            flags.add("avx512bw")
        if "amx_tile" in flags:
            flags.add("amx_bf16")
    try:
        cap = str(torch.backends.cpu.get_cpu_capability())
    except Exception:  # pragma: no cover - very old torch
        cap = "DEFAULT"
    isa = os.environ.get("ONEDNN_MAX_CPU_ISA") or os.environ.get("DNNL_MAX_CPU_ISA") or None
    return CpuInfo(model=model or platform.processor() or "unknown CPU", flags=frozenset(flags),
                   aten_capability=cap, onednn_max_isa=isa)


def cpu_has_amx_bf16() -> bool:
    """Whether this CPU has the AMX-BF16 matrix unit and oneDNN may use it."""
    return detect_cpu().amx_bf16


def resolve_device(device: str | torch.device | None = None) -> torch.device:
    """``None``/``"auto"``: CUDA if available, else MPS, else CPU; otherwise the device asked for."""
    if device is None or device == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
            return torch.device("mps")
        return torch.device("cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} requested but CUDA is not available")
    if dev.type == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise ValueError(f"device {device!r} requested but MPS is not available")
    return dev


def resolve_dtype(dtype: str | torch.dtype | None, device: torch.device, cpu: CpuInfo | None = None) -> torch.dtype:
    """Map ``"auto"``/``None``/a name/a torch dtype to the dtype used on ``device`` (see module docstring)."""
    if isinstance(dtype, torch.dtype):
        if dtype not in (torch.float32, torch.float16, torch.bfloat16):
            raise ValueError(f"unsupported dtype {dtype}; use float32, float16 or bfloat16")
        return dtype
    if dtype is None or dtype == "auto":
        if device.type == "cpu":
            return torch.bfloat16 if (cpu or detect_cpu()).amx_bf16 else torch.float32
        if device.type == "cuda":
            return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        if device.type == "mps":
            return torch.float16
        return torch.float32
    try:
        return DTYPE_NAMES[str(dtype).lower()]
    except KeyError:
        raise ValueError(f"unknown dtype {dtype!r}; use one of auto, {', '.join(sorted(set(DTYPE_NAMES)))}") from None


def default_channels_last(device: torch.device, dtype: torch.dtype, cpu: CpuInfo | None = None,
                          module: str = "unet") -> bool:
    """Channels-last for ``module`` (``"unet"`` or ``"vae"``): see :func:`runtime_plan` (measured per CPU kind)."""
    if module not in ("unet", "vae"):
        raise ValueError(f"module must be 'unet' or 'vae', got {module!r}")
    if device.type != "cpu":
        return False
    kind = (cpu or detect_cpu()).kind
    if dtype == torch.bfloat16:
        return kind == "amx"
    kinds = UNET_CHANNELS_LAST_FP32_KINDS if module == "unet" else VAE_CHANNELS_LAST_FP32_KINDS
    return dtype == torch.float32 and kind in kinds


def default_compile(device: torch.device, dtype: torch.dtype, cpu: CpuInfo | None = None) -> bool:
    """``torch.compile`` the UNet and the VAE: see :func:`runtime_plan`."""
    return device.type == "cpu" and dtype == torch.float32 and (cpu or detect_cpu()).kind in COMPILE_FP32_KINDS


def default_decode_batch_size(device: torch.device, dtype: torch.dtype, cpu: CpuInfo | None = None) -> int | None:
    """Members per VAE-decoder call (``None``: the pipeline's batch size): see :func:`runtime_plan`."""
    if device.type != "cpu" or dtype != torch.float32:
        return None
    return CPU_DECODE_BATCH_SIZE.get((cpu or detect_cpu()).kind)


@dataclass(frozen=True)
class RuntimePlan:
    """How the depth model runs: device, dtype, memory format (``channels_last``: the UNet's;
    ``vae_channels_last``: the VAE's, None = the same), compilation, decoder batch."""

    device: torch.device
    dtype: torch.dtype
    channels_last: bool
    compile: bool
    decode_batch_size: int | None
    cpu_kind: str | None = None
    vae_channels_last: bool | None = None

    @property
    def vae_memory_format_channels_last(self) -> bool:
        return self.channels_last if self.vae_channels_last is None else self.vae_channels_last

    def describe(self) -> str:
        fmt = lambda cl: "channels-last" if cl else "contiguous"  # noqa: E731
        vae_cl = self.vae_memory_format_channels_last
        layout = fmt(self.channels_last) if vae_cl == self.channels_last else \
            f"UNet {fmt(self.channels_last)}, VAE {fmt(vae_cl)}"
        parts = [str(self.device), str(self.dtype).replace("torch.", ""), layout]
        if self.compile:
            parts.append("torch.compile")
        if self.decode_batch_size is not None:
            parts.append(f"decoder batch {self.decode_batch_size}")
        if self.cpu_kind:
            parts.append(f"CPU code path {self.cpu_kind}")
        return ", ".join(parts)


def runtime_plan(device: str | torch.device | None = None, dtype: str | torch.dtype | None = "auto",
                 channels_last: bool | None = None, compile: bool | None = None,
                 decode_batch_size: int | None = None, cpu: CpuInfo | None = None) -> RuntimePlan:
    """Resolve every ``None``/``"auto"`` choice for ``device`` (and, on a CPU, its :class:`CpuInfo`,
    detected unless given).  Explicit arguments always win (``channels_last`` given: for both modules)."""
    dev = resolve_device(device)
    info = (cpu or detect_cpu()) if dev.type == "cpu" else None
    dt = resolve_dtype(dtype, dev, info)
    if channels_last is None:
        cl, vae_cl = default_channels_last(dev, dt, info, "unet"), default_channels_last(dev, dt, info, "vae")
    else:
        cl = vae_cl = bool(channels_last)
    comp = default_compile(dev, dt, info) if compile is None else bool(compile)
    dbs = default_decode_batch_size(dev, dt, info) if decode_batch_size is None else int(decode_batch_size)
    if dbs is not None and dbs < 1:
        raise ValueError(f"decode_batch_size must be >= 1, got {dbs}")
    return RuntimePlan(dev, dt, cl, comp, dbs, info.kind if info is not None else None, vae_cl)
