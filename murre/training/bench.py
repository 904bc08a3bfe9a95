"""Benchmark of one Murre training step: samples/s and peak memory (``scripts/bench_train.py`` prints it).

A step is exactly what :class:`murre.training.module.MurreTrainingModule` runs: frozen-VAE encoding of the image,
the densified depth and the GT depth (``MurrePipeline.encode_conditions`` + ``encode_depth``), DDPM noising, the
13-channel UNet forward + backward, the masked MSE, an Adam step, and the EMA update when enabled.  Each
configuration runs in a fresh process (:func:`run`), so its peak memory is its own (CUDA: peak allocated; CPU:
peak resident set size of the process).  A configuration is ``fp32`` or ``bf16`` with options joined by ``+``:

    fp32              float32 everywhere
    bf16              bf16 autocast (Lightning's "bf16-mixed"), frozen VAE cast to bf16
    +cl               channels-last memory format
    +gc               gradient checkpointing
    +ema              EMA of the UNet weights (float32 shadow)

Reference (the paper): 8 A100, batch 128, ~25 h for 50 epochs of 86.4k frames = ~6 samples/s per GPU.
"""
from __future__ import annotations

import json
import subprocess
import sys
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass
from typing import Callable, Sequence

from murre.core.memory import available_bytes, peak_rss_bytes

__all__ = ["PAPER_SAMPLES_PER_S_PER_GPU", "DEFAULT_CONFIGS", "StepBench", "parse_config", "measure_step",
           "memory_needed", "run", "format_result"]

PAPER_SAMPLES_PER_S_PER_GPU = 86_386 * 50 / (25 * 3600) / 8
DEFAULT_CONFIGS = ("fp32", "bf16", "bf16+cl", "bf16+cl+gc", "bf16+cl+gc+ema")
SD2_UNET_PARAMS = 865e6


@dataclass
class StepBench:
    """What every configuration of one benchmark run shares; ``None`` sizes take the device's defaults
    (:meth:`resolved`: 384x512, batch 16, 10 steps on a GPU; 192x256, batch 1, 2 steps on the CPU)."""
    device: str = "auto"
    model: str = "sd2"  # sd2 (full-size UNet, random weights) | tiny
    height: int | None = None
    width: int | None = None
    batch: int | None = None
    steps: int | None = None
    warmup: int = 1
    threads: int | None = None

    def resolved(self) -> "StepBench":
        device = self.device
        if device == "auto":
            import torch

            device = "cuda" if torch.cuda.is_available() else "cpu"
        gpu = device.startswith("cuda")
        return StepBench(device=device, model=self.model, height=self.height or (384 if gpu else 192),
                         width=self.width or (512 if gpu else 256), batch=self.batch or (16 if gpu else 1),
                         steps=self.steps or (10 if gpu else 2), warmup=self.warmup, threads=self.threads)


def parse_config(config: str) -> dict:
    """``"bf16+cl+gc"`` -> ``{"bf16": True, "cl": True, "gc": True, "ema": False}``; ValueError naming it."""
    parts = config.split("+")
    if parts[0] not in ("fp32", "bf16"):
        raise ValueError(f"config {config!r} must start with fp32 or bf16")
    unknown = set(parts[1:]) - {"cl", "gc", "ema"}
    if unknown:
        raise ValueError(f"config {config!r}: unknown options {sorted(unknown)}")
    return {"bf16": parts[0] == "bf16", "cl": "cl" in parts, "gc": "gc" in parts, "ema": "ema" in parts}


def _batch(B: int, H: int, W: int, device, seed: int = 0) -> dict:
    import torch

    g = torch.Generator().manual_seed(seed)
    return {"image": (torch.rand((B, 3, H, W), generator=g) * 2 - 1).to(device),
            "dense": torch.rand((B, 1, H, W), generator=g).to(device),
            "distance": (torch.rand((B, 1, H, W), generator=g) * 0.5).to(device),
            "depth": torch.rand((B, 1, H, W), generator=g).to(device),
            "depth_valid": torch.ones((B, 1, H, W), dtype=torch.bool).to(device)}


def measure_step(config: str, bench: StepBench) -> dict:
    """One configuration in this process (``bench`` resolved): the median step's time, its phases, peak memory."""
    import torch

    from murre.training.components import random_sd2, tiny  # lazy: diffusers
    from murre.training.module import MurreTrainingModule  # lazy: diffusers, pytorch_lightning

    opt = parse_config(config)
    device = torch.device(bench.device)
    if device.type == "cpu" and bench.threads:
        torch.set_num_threads(bench.threads)
    comps = random_sd2(0) if bench.model == "sd2" else tiny(0)
    module = MurreTrainingModule(comps, gradient_checkpointing=opt["gc"], channels_last=opt["cl"],
                                 frozen_dtype="bf16" if opt["bf16"] else None,
                                 ema={"enabled": opt["ema"], "decay": 0.999})  # Adam at its default lr
    module.to(device)
    module.train()
    optim = module.configure_optimizers()["optimizer"]
    module._ensure_ema()
    batch = _batch(bench.batch, bench.height, bench.width, device)
    ctx = torch.autocast(device.type, dtype=torch.bfloat16) if opt["bf16"] else nullcontext()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return time.perf_counter()

    times, phases = [], []
    for i in range(bench.warmup + bench.steps):
        t0 = sync()
        with ctx:
            loss, _ = module.compute_loss(batch, (0, i))
        t1 = sync()
        loss.backward()
        t2 = sync()
        optim.step()
        optim.zero_grad(set_to_none=True)
        if module.ema is not None:
            module.ema.update(module.unet, i)
        t3 = sync()
        times.append(t3 - t0)
        phases.append((t1 - t0, t2 - t1, t3 - t2))
        if not torch.isfinite(loss):
            raise RuntimeError(f"non-finite loss in the benchmark ({config})")
    order = sorted(range(bench.warmup, len(times)), key=lambda j: times[j])
    mid = order[len(order) // 2]  # the median step
    t = times[mid]
    peak = torch.cuda.max_memory_allocated(device) if device.type == "cuda" else peak_rss_bytes()
    n_params = sum(p.numel() for p in module.unet.parameters())
    return {"config": config, "device": str(device), "height": bench.height, "width": bench.width,
            "batch": bench.batch, "seconds_per_step": t, "samples_per_s": bench.batch / t, "peak_mem_gb": peak / 2 ** 30,
            "forward_s": phases[mid][0], "backward_s": phases[mid][1], "optimizer_s": phases[mid][2],
            "unet_params": n_params, "steps": bench.steps,
            "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None}


def memory_needed(config: str) -> float:
    """Bytes a CPU step of the full-size UNet needs: fp32 weights + grads + 2 Adam moments (+ EMA shadow) + ~2 GB
    of activations and VAE (measured peak: 14.3 GiB)."""
    return SD2_UNET_PARAMS * (16 + (4 if "ema" in config else 0)) + 2e9


# a configuration in a fresh interpreter: its peak memory is its own
_CHILD = ("import json, sys; from murre.training.bench import StepBench, measure_step; "
          "a = json.loads(sys.argv[1]); "
          "print('RESULT ' + json.dumps(measure_step(a['config'], StepBench(**a['bench']))), flush=True)")


def run(configs: Sequence[str], bench: StepBench, log: Callable[[str], None] = print) -> list[dict]:
    """Each configuration in its own process, one line each as it finishes; the results (a dict per
    configuration; ``{"config", "skipped"}`` when the CPU has too little memory, ``{"config", "error"}`` when
    the process failed, with its last line)."""
    for c in configs:
        parse_config(c)
    bench = bench.resolved()
    gpu = bench.device.startswith("cuda")
    log(f"training step, {bench.model} UNet (random weights), {bench.height}x{bench.width}, batch {bench.batch}, "
        f"{bench.device}; median of {bench.steps} steps after {bench.warmup} warm-up")
    results = []
    for c in configs:
        if not gpu and bench.model == "sd2":
            need, avail = memory_needed(c), available_bytes()
            if avail < need:
                log(f"  {c:18s} skipped: needs ~{need / 2 ** 30:.0f} GiB, {avail / 2 ** 30:.1f} GiB available")
                results.append({"config": c, "skipped": "memory"})
                continue
        arg = json.dumps({"config": c, "bench": asdict(bench)})
        r = subprocess.run([sys.executable, "-c", _CHILD, arg], capture_output=True, text=True)
        line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
        if r.returncode != 0 or not line:
            err = (r.stderr.strip().splitlines() or ["?"])[-1]
            log(f"  {c:18s} failed: {err}")
            results.append({"config": c, "error": err})
            continue
        res = json.loads(line[0][len("RESULT "):])
        results.append(res)
        log(format_result(res))
    log(f"paper: ~{PAPER_SAMPLES_PER_S_PER_GPU:.1f} samples/s per A100 (batch 16/GPU, 384x512, 8 GPUs)")
    return results


def format_result(res: dict) -> str:
    c = res["config"]
    return (f"  {c:18s} {res['seconds_per_step']:8.3f} s/step  {res['samples_per_s']:7.2f} samples/s  "
            f"peak {res['peak_mem_gb']:6.2f} GiB   (encode+forward {res['forward_s']:.2f} s, backward "
            f"{res['backward_s']:.2f} s, optimizer{'+EMA' if 'ema' in c else ''} {res['optimizer_s']:.2f} s)")
