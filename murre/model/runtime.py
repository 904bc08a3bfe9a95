"""Device, dtype and memory-format choices for running the depth model.

Defaults (``dtype="auto"``, ``channels_last=None``):

* CPU with AMX-BF16 (Intel Sapphire Rapids and later): bfloat16 weights and activations, channels-last
  memory format (measured on a 2-core AMX CPU, full-size SD2 UNet at 384x512: one step 3.5 s fp32,
  1.2 s bf16 + channels-last; VAE decoder 12.3 s -> 2.8 s);
* other CPUs: float32, contiguous;
* CUDA: bfloat16 where the GPU supports it, else float16; contiguous;
* MPS: float16.

``"fp32"`` (or ``torch.float32``) is always selectable.
"""
from __future__ import annotations

import functools
from pathlib import Path

import torch

__all__ = ["cpu_has_amx_bf16", "resolve_device", "resolve_dtype", "default_channels_last", "DTYPE_NAMES"]

DTYPE_NAMES: dict[str, torch.dtype] = {
    "fp32": torch.float32, "float32": torch.float32,
    "fp16": torch.float16, "float16": torch.float16, "half": torch.float16,
    "bf16": torch.bfloat16, "bfloat16": torch.bfloat16,
}


@functools.lru_cache(maxsize=1)
def cpu_has_amx_bf16() -> bool:
    """Whether this CPU has the AMX-BF16 matrix unit (``/proc/cpuinfo`` flag, else torch's probe)."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        try:
            for line in cpuinfo.read_text().splitlines():
                if line.startswith("flags"):
                    return "amx_bf16" in line.split()
        except OSError:
            pass
    probe = getattr(torch.cpu, "_is_amx_tile_supported", None)
    return bool(probe()) if probe is not None else False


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


def resolve_dtype(dtype: str | torch.dtype | None, device: torch.device) -> torch.dtype:
    """Map ``"auto"``/``None``/a name/a torch dtype to the dtype used on ``device`` (see module docstring)."""
    if isinstance(dtype, torch.dtype):
        if dtype not in (torch.float32, torch.float16, torch.bfloat16):
            raise ValueError(f"unsupported dtype {dtype}; use float32, float16 or bfloat16")
        return dtype
    if dtype is None or dtype == "auto":
        if device.type == "cpu":
            return torch.bfloat16 if cpu_has_amx_bf16() else torch.float32
        if device.type == "cuda":
            return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        if device.type == "mps":
            return torch.float16
        return torch.float32
    try:
        return DTYPE_NAMES[str(dtype).lower()]
    except KeyError:
        raise ValueError(f"unknown dtype {dtype!r}; use one of auto, {', '.join(sorted(set(DTYPE_NAMES)))}") from None


def default_channels_last(device: torch.device, dtype: torch.dtype) -> bool:
    """Channels-last pays off for bf16 convolutions on AMX CPUs (oneDNN); elsewhere keep contiguous."""
    return device.type == "cpu" and dtype == torch.bfloat16 and cpu_has_amx_bf16()
