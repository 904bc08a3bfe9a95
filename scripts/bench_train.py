#!/usr/bin/env python
"""Benchmark one Murre training step: samples/s and peak memory, full SD2-size UNet (random weights).

A step is exactly what :class:`murre.training.MurreTrainingModule` runs: frozen-VAE encoding of the image,
the densified depth and the GT depth (``MurrePipeline.encode_conditions`` + ``encode_depth``), DDPM
noising, the 13-channel UNet forward + backward, the masked MSE, an Adam step, and the EMA update when
enabled.  Each configuration runs in a fresh subprocess, so its peak memory is its own (CUDA: peak
allocated; CPU: peak resident set size of the process).  Options combine:

    fp32              float32 everywhere
    bf16              bf16 autocast (Lightning's "bf16-mixed"), frozen VAE cast to bf16
    +cl               channels-last memory format
    +gc               gradient checkpointing
    +ema              EMA of the UNet weights (float32 shadow)

Examples:
    python scripts/bench_train.py                                   # CPU: 192x256, batch 1
    python scripts/bench_train.py --device cuda --batch 16          # GPU: 384x512 (the paper's per-GPU batch)

Reference (the paper): 8 A100, batch 128, ~25 h for 50 epochs of 86.4k frames = ~6 samples/s per GPU.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from contextlib import nullcontext
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

PAPER_SAMPLES_PER_S_PER_GPU = 86_386 * 50 / (25 * 3600) / 8
DEFAULT_CONFIGS = ("fp32", "bf16", "bf16+cl", "bf16+cl+gc", "bf16+cl+gc+ema")


def _mem_available() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def _peak_rss() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    return 0


def _parse(config: str) -> dict:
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


def child(args) -> dict:
    import torch

    from murre.training.components import random_sd2, tiny
    from murre.training.module import MurreTrainingModule

    opt = _parse(args.config)
    device = torch.device(args.device)
    if device.type == "cpu" and args.threads:
        torch.set_num_threads(args.threads)
    comps = random_sd2(0) if args.model == "sd2" else tiny(0)
    module = MurreTrainingModule(comps, gradient_checkpointing=opt["gc"], channels_last=opt["cl"],
                                 frozen_dtype="bf16" if opt["bf16"] else None,
                                 ema={"enabled": opt["ema"], "decay": 0.999})  # Adam at its default lr
    module.to(device)
    module.train()
    optim = module.configure_optimizers()["optimizer"]
    module._ensure_ema()
    batch = _batch(args.batch, args.height, args.width, device)
    ctx = torch.autocast(device.type, dtype=torch.bfloat16) if opt["bf16"] else nullcontext()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return time.perf_counter()

    times, phases = [], []
    for i in range(args.warmup + args.steps):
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
            raise RuntimeError(f"non-finite loss in the benchmark ({args.config})")
    order = sorted(range(args.warmup, len(times)), key=lambda j: times[j])
    mid = order[len(order) // 2]  # the median step
    t = times[mid]
    peak = torch.cuda.max_memory_allocated(device) if device.type == "cuda" else _peak_rss()
    n_params = sum(p.numel() for p in module.unet.parameters())
    return {"config": args.config, "device": str(device), "height": args.height, "width": args.width,
            "batch": args.batch, "seconds_per_step": t, "samples_per_s": args.batch / t, "peak_mem_gb": peak / 2 ** 30,
            "forward_s": phases[mid][0], "backward_s": phases[mid][1], "optimizer_s": phases[mid][2],
            "unet_params": n_params, "steps": args.steps,
            "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Training-step benchmark (samples/s, peak memory).")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--model", choices=("sd2", "tiny"), default="sd2")
    ap.add_argument("--height", type=int, default=None)
    ap.add_argument("--width", type=int, default=None)
    ap.add_argument("--batch", type=int, default=None)
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--configs", nargs="+", default=list(DEFAULT_CONFIGS))
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    ap.add_argument("--config", help=argparse.SUPPRESS)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.device == "auto":
        import torch

        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    gpu = args.device.startswith("cuda")
    args.height = args.height or (384 if gpu else 192)
    args.width = args.width or (512 if gpu else 256)
    args.batch = args.batch or (16 if gpu else 1)
    args.steps = args.steps or (10 if gpu else 2)
    if args.child:
        print("RESULT " + json.dumps(child(args)), flush=True)
        return 0

    for c in args.configs:
        _parse(c)
    results = []
    print(f"training step, {args.model} UNet (random weights), {args.height}x{args.width}, batch {args.batch}, "
          f"{args.device}; median of {args.steps} steps after {args.warmup} warm-up")
    for c in args.configs:
        if not gpu and args.model == "sd2":
            # fp32 weights + grads + 2 Adam moments (+ EMA shadow) + ~2 GB activations/VAE (measured peak: 14.3 GiB)
            need = 865e6 * (16 + (4 if "ema" in c else 0)) + 2e9
            avail = _mem_available()
            if avail is not None and avail < need:
                print(f"  {c:18s} skipped: needs ~{need / 2 ** 30:.0f} GiB, {avail / 2 ** 30:.1f} GiB available")
                results.append({"config": c, "skipped": "memory"})
                continue
        cmd = [sys.executable, __file__, "--child", "--config", c, "--device", args.device, "--model", args.model,
               "--height", str(args.height), "--width", str(args.width), "--batch", str(args.batch),
               "--steps", str(args.steps), "--warmup", str(args.warmup)]
        if args.threads:
            cmd += ["--threads", str(args.threads)]
        r = subprocess.run(cmd, capture_output=True, text=True)
        line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
        if r.returncode != 0 or not line:
            err = (r.stderr.strip().splitlines() or ["?"])[-1]
            print(f"  {c:18s} failed: {err}")
            results.append({"config": c, "error": err})
            continue
        res = json.loads(line[0][len("RESULT "):])
        results.append(res)
        print(f"  {c:18s} {res['seconds_per_step']:8.3f} s/step  {res['samples_per_s']:7.2f} samples/s  "
              f"peak {res['peak_mem_gb']:6.2f} GiB   (encode+forward {res['forward_s']:.2f} s, backward "
              f"{res['backward_s']:.2f} s, optimizer{'+EMA' if 'ema' in c else ''} {res['optimizer_s']:.2f} s)", flush=True)
    print(f"paper: ~{PAPER_SAMPLES_PER_S_PER_GPU:.1f} samples/s per A100 (batch 16/GPU, 384x512, 8 GPUs)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 1 if any("error" in r for r in results) else 0


if __name__ == "__main__":
    from murre.core import signals

    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    with signals.cli("rerun the benchmark"):
        sys.exit(main())
