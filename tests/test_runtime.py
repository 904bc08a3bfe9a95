"""Per-CPU runtime choice: detection from /proc/cpuinfo flags, torch's ATen capability and oneDNN's ISA limit
(mocked), and the plan each kind of CPU gets (AMX: bf16 + channels-last; AVX2/AVX-512 without AMX: fp32)."""
from __future__ import annotations

import pytest
import torch

from murre.depth.model import runtime
from murre.depth.model.runtime import CpuInfo, detect_cpu, runtime_plan

CPU = torch.device("cpu")
SPR_FLAGS = "fpu sse4_2 avx avx2 fma avx512f avx512dq avx512cd avx512bw avx512vl avx512_bf16 avx512_vnni amx_bf16 amx_tile amx_int8"
SKX_FLAGS = "fpu sse4_2 avx avx2 fma avx512f avx512dq avx512cd avx512bw avx512vl"
EPYC_FLAGS = "fpu sse4_2 avx avx2 fma bmi2 sha_ni"  # AMD EPYC (Zen 2/3): AVX2 only


def cpuinfo_text(model: str, flags: str) -> str:
    return (f"processor\t: 0\nvendor_id\t: X\nmodel name\t: {model}\nflags\t\t: {flags}\n\n"
            f"processor\t: 1\nmodel name\t: {model}\nflags\t\t: {flags}\n")


@pytest.fixture
def fake_cpu(monkeypatch, tmp_path):
    """fake_cpu(model, flags, aten="AVX512", onednn=None): detect_cpu() then sees that machine."""

    def make(model: str, flags: str, aten: str = "AVX512", onednn: str | None = None) -> CpuInfo:
        f = tmp_path / "cpuinfo"
        f.write_text(cpuinfo_text(model, flags))
        monkeypatch.setattr(runtime, "CPUINFO_PATH", str(f))
        monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: aten)
        for var in ("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA"):
            monkeypatch.delenv(var, raising=False)
        if onednn is not None:
            monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", onednn)
        detect_cpu.cache_clear()
        return detect_cpu()

    yield make
    detect_cpu.cache_clear()


def test_detection_reads_flags_model_and_limits(fake_cpu):
    spr = fake_cpu("Intel(R) Xeon(R) Platinum 8480+", SPR_FLAGS)
    assert spr.model == "Intel(R) Xeon(R) Platinum 8480+" and spr.kind == "amx" and spr.amx_bf16 and spr.avx512_bf16
    assert "AMX-BF16" in spr.describe() and "Platinum 8480+" in spr.describe()
    assert fake_cpu("AMD EPYC 7B13 64-Core Processor", EPYC_FLAGS, aten="AVX2").kind == "avx2"
    skx = fake_cpu("Intel(R) Xeon(R) Processor @ 2.00GHz", SKX_FLAGS)
    assert skx.kind == "avx512" and not skx.amx_bf16 and "no AMX" in skx.describe()
    # the ISA restrictions a benchmark uses to measure the AVX2 path on an AVX-512/AMX machine
    assert fake_cpu("x", SKX_FLAGS, aten="AVX2", onednn="AVX2").kind == "avx2"
    limited = fake_cpu("x", SPR_FLAGS, aten="AVX512", onednn="AVX512_CORE")
    assert limited.kind == "avx512" and not limited.amx_bf16  # oneDNN may not use AMX: no bf16 by default
    assert fake_cpu("x", SPR_FLAGS, onednn="AVX512_CORE_AMX").kind == "amx"
    assert fake_cpu("x", SPR_FLAGS, onednn="avx10_1_512_amx").kind == "amx"  # names are case-insensitive
    assert fake_cpu("x", "fpu sse4_2", aten="DEFAULT").kind == "baseline"


def test_cpu_info_without_proc_cpuinfo_uses_torch_probes(monkeypatch):
    monkeypatch.setattr(runtime, "_cpuinfo_fields", lambda: (None, None))
    monkeypatch.setattr(torch.cpu, "_is_avx2_supported", lambda: True, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_supported", lambda: False, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False, raising=False)
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX2")
    detect_cpu.cache_clear()
    try:
        info = detect_cpu()
        assert info.kind == "avx2" and "avx2" in info.flags and not info.amx_bf16
    finally:
        detect_cpu.cache_clear()


def test_runtime_plan_per_cpu_kind(fake_cpu):
    """The measured per-kind choices (docs/measurements/inference.md): AMX: bf16, channels-last
    throughout; AVX-512 / AVX2 without AMX: fp32, the VAE channels-last, the UNet contiguous, the decoder one member at a
    time; explicit arguments win."""
    amx = runtime_plan("cpu", "auto", cpu=fake_cpu("Intel(R) Xeon(R) Platinum 8480+", SPR_FLAGS))
    assert amx.dtype == torch.bfloat16 and amx.channels_last and amx.vae_memory_format_channels_last
    assert amx.decode_batch_size is None and not amx.compile and amx.cpu_kind == "amx"
    for info in (fake_cpu("AMD EPYC 7B13", EPYC_FLAGS, aten="AVX2"), fake_cpu("Xeon", SKX_FLAGS),
                 fake_cpu("Xeon", SKX_FLAGS, aten="AVX2", onednn="AVX2")):
        plan = runtime_plan("cpu", "auto", cpu=info)
        assert plan.dtype == torch.float32 and not plan.channels_last and plan.vae_memory_format_channels_last
        assert plan.decode_batch_size == 1 and not plan.compile
        assert "UNet contiguous, VAE channels-last" in plan.describe() and "decoder batch 1" in plan.describe()
    info = fake_cpu("AMD EPYC 7B13", EPYC_FLAGS, aten="AVX2")
    both = runtime_plan("cpu", "auto", channels_last=True, decode_batch_size=3, cpu=info)
    assert both.channels_last and both.vae_memory_format_channels_last and both.decode_batch_size == 3
    assert runtime_plan("cpu", "bf16", cpu=info).decode_batch_size is None  # the fp32 measurement only
    with pytest.raises(ValueError, match="decode_batch_size"):
        runtime_plan("cpu", "fp32", decode_batch_size=0, cpu=info)


def test_set_runtime_gives_each_module_its_memory_format(fake_cpu):
    from murre.depth.pipeline import MurrePipeline
    from murre.training.components import tiny

    fake_cpu("AMD EPYC 7B13", EPYC_FLAGS, aten="AVX2")
    c = tiny(0)
    from diffusers import DDIMScheduler

    pipe = MurrePipeline(unet=c.unet, vae=c.vae, scheduler=DDIMScheduler(**c.scheduler_config),
                         empty_text_embedding=c.empty_text_embedding).set_runtime("cpu", "auto")
    is_cl = lambda w: w.is_contiguous(memory_format=torch.channels_last) and not w.is_contiguous()  # noqa: E731
    assert not is_cl(pipe.unet.conv_in.weight) and is_cl(pipe.vae.decoder.conv_in.weight)
    assert pipe.runtime_plan.decode_batch_size == 1
    pipe.set_runtime("cpu", "fp32", channels_last=True)
    assert is_cl(pipe.unet.conv_in.weight) and is_cl(pipe.vae.encoder.conv_in.weight)
