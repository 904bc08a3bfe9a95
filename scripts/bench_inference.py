"""Benchmark Murre inference per view: this pipeline against the release's CPU behaviour.

Both use the same full-size SD2 UNet (13 input channels) and SD VAE, built from their configs with random
weights (nothing is downloaded), the same inputs and the same initial noise:

* ours: ``MurrePipeline.__call__`` with the runtime chosen for this machine (``--dtype/--channels-last/
  --compile/--decode-batch-size auto``: :func:`murre.depth.model.runtime.runtime_plan`): the conditioning of
  :func:`murre.depth.conditioning.build_conditioning`, image and condition latents encoded once per view,
  ensemble members denoised in batches;
* reference, what the released code does on a CPU: float32, contiguous, eager; its conditioning (the whole
  map clipped and normalised, n <= 0 treated as empty, a KD-tree query for every empty pixel, OpenCV's
  distance map); then for every member, one after the other at batch 1: VAE-encode the image and the
  condition, denoise, decode.

Per configuration it prints the CPU model and ISA (and the GPU), wall time split into prepare
(conditioning) / encode / denoise / decode, the first call (compilation, oneDNN warm-up), peak memory
(CPU: weights + growth of the process RSS during the run, sampled, approximate; CUDA: peak allocated),
FLOPs counted with FlopCounterMode on eager runs, achieved TFLOP/s, the speed-up reference/ours, the CPU
pressure (Linux PSI) during the reported run, each phase's GFLOP/s (encode: VAE encoder, denoise: UNet,
decode: VAE decoder) with its share of this CPU's fp32 peak (a large matmul and a 3x3 conv, measured once
per run and printed with the CPU model and its SIMD level), and how far our normalised depth is from the
reference's.  The logic is in ``murre.depth.bench``; this script parses the arguments.
Runs of the two methods are interleaved and the median of ``--repeats`` reported, so load from other
processes on a shared machine affects both alike; denormals are flushed for both.

Examples:
    python scripts/bench_inference.py                       # the CPU acceptance run: 256x320, 2 steps x 3
    python scripts/bench_inference.py --device cuda --height 680 --width 1200 --configs 10x5 1x1:lcm \\
        --dtype bf16 --no-reference                          # what scripts/bench_gpu.sh runs
"""
from __future__ import annotations

import argparse
import os

from murre.depth.bench import parse_config, run_inference_benchmark


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--configs", nargs="+", default=["2x3"],
                    help="STEPSxENSEMBLE[:lcm], e.g. 2x3 10x5 1x1:lcm (':lcm': the LCM scheduler, both methods)")
    ap.add_argument("--batch-size", type=int, help="ours: members per UNet/VAE call (default: ensemble)")
    ap.add_argument("--dtype", nargs="+", default=["auto"], help="ours: auto | fp32 | bf16 | fp16 (several: each)")
    ap.add_argument("--channels-last", choices=["auto", "on", "off"], default="auto")
    ap.add_argument("--compile", choices=["auto", "on", "off"], default="auto", help="ours: torch.compile")
    ap.add_argument("--decode-batch-size", type=int, default=None, help="ours: members per decoder call")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--threads", type=int, default=os.cpu_count(), help="CPU threads (torch.set_num_threads)")
    ap.add_argument("--tiny", action="store_true", help="tiny random models instead of SD2 size (smoke test)")
    ap.add_argument("--no-reference", action="store_true", help="time ours only")
    ap.add_argument("--min-speedup", type=float, default=None,
                    help="exit 1 if reference/ours is below this (default: 4 on AMX CPUs, 2 on other CPUs)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per method and config (median kept)")
    ap.add_argument("--keep-denormals", action="store_true",
                    help="do not flush denormals (random weights make many; slows fp32 CPU convs several-fold)")
    ap.add_argument("--no-flops", action="store_true",
                    help="skip the FLOP count (one extra eager run per method; FLOPs depend on the sizes only)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    for c in args.configs:
        try:
            parse_config(c)
        except ValueError:
            ap.error(f"--configs entries must look like 2x3 or 1x1:lcm (steps x ensemble[:scheduler]), got {c!r}")
    return run_inference_benchmark(args)



if __name__ == "__main__":
    from murre.core.cli import run_main

    run_main(main, "rerun the benchmark")
