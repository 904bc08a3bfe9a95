"""Benchmark Murre inference per view: this pipeline vs. a reference following the release's design.

Both runs use the same full-size SD2 UNet (13 input channels) and SD VAE, built from their configs with
random weights (nothing is downloaded), the same inputs and the same initial noise:

* ours: ``MurrePipeline.__call__`` with the chosen dtype (default: bf16 + channels-last on AMX CPUs),
  image and condition latents encoded once per view, ensemble members denoised and decoded in batches;
* reference: float32, contiguous, the image and the condition re-encoded for every ensemble member,
  members denoised and decoded one at a time (what the released code does).

Per configuration it prints wall time split into prepare / encode / denoise / decode, peak memory (CPU:
weights + growth of the process RSS during the run, sampled, approximate; CUDA: peak allocated), FLOPs
counted with FlopCounterMode on a warm-up run, achieved TFLOP/s, the speed-up reference/ours, the CPU
pressure (Linux PSI) during the kept run, and how far our normalised depth is from the reference's (the
effect of the dtype).  Runs of the two methods are interleaved and the fastest of ``--repeats`` kept,
so load from other processes on a shared machine affects both alike; denormals are flushed for both.

Example (the CPU acceptance run):
    python scripts/bench_inference.py --height 256 --width 320 --configs 2x3 1x1
"""
from __future__ import annotations

import argparse
import copy
import os
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
import torch


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class PeakMemory:
    """Peak memory of a block. CUDA: peak allocated (weights included). CPU: ``peak`` is the growth of the
    process RSS over its value at entry (sampled every 5 ms), i.e. the run's working memory; add the
    weights' size for a per-method total (both methods' weights live in this process)."""

    def __init__(self, device: torch.device):
        self.device = device
        self.peak = 0
        self._start = 0
        self._stop = threading.Event()

    def __enter__(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
        elif os.path.exists("/proc/self/statm"):
            self._start = self.peak = _rss_bytes()
            self._thread = threading.Thread(target=self._sample, daemon=True)
            self._thread.start()
        return self

    def _sample(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss_bytes())
            self._stop.wait(0.005)

    def __exit__(self, *exc):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            self.peak = torch.cuda.max_memory_allocated(self.device)
        elif hasattr(self, "_thread"):
            self._stop.set()
            self._thread.join()
            self.peak = max(self.peak, _rss_bytes()) - self._start
        return False


def weight_bytes(pipe) -> int:
    return sum(p.numel() * p.element_size() for m in (pipe.unet, pipe.vae) for p in m.parameters())


def count_flops(fn) -> tuple[float, object]:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc:
        out = fn()
    return float(fc.get_total_flops()), out


def build_models(tiny: bool, seed: int):
    from diffusers import AutoencoderKL, DDIMScheduler, UNet2DConditionModel

    from murre.model.configs import SD2_TEXT_TOKENS, ddim_scheduler_config, sd2_unet_config, sd_vae_config
    from murre.model.tiny import TINY_MAX_TOKENS, tiny_unet_config, tiny_vae_config

    torch.manual_seed(seed)
    ucfg, vcfg = (tiny_unet_config(), tiny_vae_config()) if tiny else (sd2_unet_config(), sd_vae_config())
    unet = UNet2DConditionModel(**ucfg).eval()
    vae = AutoencoderKL(**vcfg).eval()
    tokens = TINY_MAX_TOKENS if tiny else SD2_TEXT_TOKENS
    emb = torch.randn(1, tokens, ucfg["cross_attention_dim"])
    return unet, vae, DDIMScheduler(**ddim_scheduler_config()), emb


def make_inputs(height: int, width: int, seed: int, density: float = 0.01):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:height, :width] / max(height, width)
    base = np.stack([np.sin(6 * xx + c) * np.cos(4 * yy - c) for c in (0.0, 1.0, 2.0)], -1)
    img = np.clip((base * 0.4 + 0.5 + rng.normal(0, 0.05, base.shape)) * 255, 0, 255).astype(np.uint8)
    depth = 2.0 + 1.5 * xx + 0.5 * np.sin(5 * yy)
    sparse = np.where(rng.random((height, width)) < density, depth, 0.0).astype(np.float32)
    return img, sparse


def reference_predict(ref, image, sparse, steps: int, ensemble: int, noise: torch.Tensor, clock_device):
    """The release's design on fp32 modules: per member, encode image + condition, denoise alone, decode."""
    from murre.model.codec import decode_depth
    from murre.pipeline import _Clock, ensemble_median, unpad

    view = ref._prepare_view(0, image, sparse, 0, True, None, None, None)
    clock = _Clock(clock_device)
    preds = []
    for e in range(ensemble):
        cond = ref.encode_conditions(view.image, view.dense, view.distance, 1)
        clock.lap("encode")
        lat = ref.denoise(cond, noise[e:e + 1], steps)
        clock.lap("denoise")
        preds.append(decode_depth(ref.vae, lat)[:, 0].cpu())
        clock.lap("decode")
    med, _ = ensemble_median(unpad(torch.cat(preds), *view.proc_size))
    times = {"prepare": view.prepare_time, **clock.times}
    return med.clamp(0, 1).numpy(), times


@dataclass
class Row:
    method: str
    steps: int
    ensemble: int
    batch: int
    dtype: str
    wall: float
    times: dict
    peak: int
    flops: float


def cpu_pressure() -> float | None:
    """Linux CPU pressure (PSI ``some avg10``, %): share of the last 10 s in which runnable tasks waited
    for a CPU; high values mean other processes were competing for the cores."""
    try:
        with open("/proc/pressure/cpu") as f:
            return float(f.readline().split()[1].split("=")[1])
    except (OSError, IndexError, ValueError):
        return None


def run_config(pipe, ref, img, sparse, steps, ensemble, batch, seed, device, repeats: int = 2
               ) -> tuple[Row, Row, float, float]:
    """FLOP-counted warm-up of each method, then ``repeats`` rounds of (ours, reference), interleaved so
    both sample the same load on a shared machine; each method's fastest run is reported."""
    H, W = sparse.shape
    noise = torch.randn(pipe.latent_shape(H, W, ensemble, 0), generator=torch.Generator().manual_seed(seed))
    kw = dict(num_inference_steps=steps, ensemble_size=ensemble, processing_resolution=0, batch_size=batch,
              latents=noise, show_progress_bar=False)
    methods = {
        "ours": (lambda: pipe(img, sparse, **kw), pipe),
        "reference": (lambda: reference_predict(ref, img, sparse, steps, ensemble, noise, device), ref),
    }
    flops = {name: count_flops(fn)[0] for name, (fn, _) in methods.items()}  # also warms oneDNN caches
    best: dict[str, tuple] = {}
    for _ in range(max(1, repeats)):
        for name, (fn, _) in methods.items():
            with PeakMemory(device) as mem:
                t0 = time.perf_counter()
                out = fn()
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                wall = time.perf_counter() - t0
            peak = max(mem.peak, best[name][2] if name in best else 0)
            if name not in best or wall < best[name][0]:
                best[name] = (wall, out, peak, cpu_pressure())
            else:
                best[name] = best[name][:2] + (peak,) + best[name][3:]
    rows, results = [], []
    for name, (_, module) in methods.items():
        wall, out, peak, psi = best[name]
        times = dict(out.timings if name == "ours" else out[1])
        times["psi"] = psi
        results.append(out.depth_normalized if name == "ours" else out[0])
        if device.type != "cuda":
            peak += weight_bytes(module)
        rows.append(Row(name, steps, ensemble, batch if name == "ours" else 1, str(module.unet.dtype).split(".")[-1],
                        wall, times, peak, flops[name]))
    diff = np.abs(results[0] - results[1])
    return rows[0], rows[1], float(diff.max()), float(diff.mean())


def format_table(rows: list[Row], height: int, width: int, device: torch.device, threads: int) -> str:
    lines = [f"device {device} ({threads} threads), {height}x{width}, per view; fastest of the timed runs",
             "| method | steps | ens | batch | dtype | prepare s | encode s | denoise s | decode s | wall s "
             "| peak mem GB | GFLOP | TFLOP/s | ref/ours | CPU PSI % |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for i in range(0, len(rows), 2):
        ours, ref = rows[i], rows[i + 1]
        for r in (ours, ref):
            t = r.times
            speed = f"{ref.wall / ours.wall:.2f}" if r is ours else ""
            psi = "n/a" if t.get("psi") is None else f"{t['psi']:.0f}"
            lines.append(f"| {r.method} | {r.steps} | {r.ensemble} | {r.batch} | {r.dtype} | {t.get('prepare', 0):.2f} "
                         f"| {t.get('encode', 0):.2f} | {t.get('denoise', 0):.2f} | {t.get('decode', 0):.2f} "
                         f"| {r.wall:.2f} | {r.peak / 2**30:.2f} | {r.flops / 1e9:.0f} "
                         f"| {r.flops / r.wall / 1e12:.3f} | {speed} | {psi} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--configs", nargs="+", default=["2x3", "1x1"], help="STEPSxENSEMBLE, e.g. 10x5 1x1")
    ap.add_argument("--batch-size", type=int, help="ours: members per UNet/VAE call (default: ensemble)")
    ap.add_argument("--dtype", default="auto", help="ours: auto | fp32 | bf16 | fp16")
    ap.add_argument("--channels-last", choices=["auto", "on", "off"], default="auto")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--threads", type=int, default=os.cpu_count(), help="CPU threads (torch.set_num_threads)")
    ap.add_argument("--tiny", action="store_true", help="tiny random models instead of SD2 size (smoke test)")
    ap.add_argument("--min-speedup", type=float, default=3.0, help="exit 1 if ref/ours is below this")
    ap.add_argument("--repeats", type=int, default=2, help="timed runs per method and config (fastest kept)")
    ap.add_argument("--keep-denormals", action="store_true",
                    help="do not flush denormals (random weights make many; slows fp32 CPU convs several-fold)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    from murre.model.runtime import resolve_device
    from murre.pipeline import MurrePipeline

    torch.set_num_threads(args.threads)
    if not args.keep_denormals:
        torch.set_flush_denormal(True)  # same setting for both methods
    device = resolve_device(args.device)
    configs = []
    for c in args.configs:
        try:
            s, e = (int(x) for x in c.lower().split("x"))
        except ValueError:
            ap.error(f"--configs entries must look like 2x3 (steps x ensemble), got {c!r}")
        configs.append((s, e))

    t0 = time.perf_counter()
    unet, vae, scheduler, emb = build_models(args.tiny, args.seed)
    ref = MurrePipeline(unet=unet, vae=vae, scheduler=scheduler, empty_text_embedding=emb)
    ref.set_runtime(device, "fp32", channels_last=False)
    pipe = MurrePipeline(unet=copy.deepcopy(unet), vae=copy.deepcopy(vae), scheduler=copy.deepcopy(scheduler),
                         empty_text_embedding=emb)
    cl = None if args.channels_last == "auto" else args.channels_last == "on"
    pipe.set_runtime(device, args.dtype, channels_last=cl)
    nparams = sum(p.numel() for p in unet.parameters()) / 1e6
    print(f"built {'tiny' if args.tiny else 'SD2-size'} UNet ({nparams:.0f} M params) + VAE in "
          f"{time.perf_counter() - t0:.1f} s; ours: {pipe.unet.dtype}, channels_last="
          f"{pipe._runtime()[2]}; reference: float32, contiguous", flush=True)

    img, sparse = make_inputs(args.height, args.width, args.seed)
    rows, diffs = [], []
    for steps, ens in configs:
        batch = args.batch_size or ens
        ours, refrow, dmax, dmean = run_config(pipe, ref, img, sparse, steps, ens, batch, args.seed, device,
                                               args.repeats)
        rows += [ours, refrow]
        diffs.append((steps, ens, dmax, dmean))
        print(f"  {steps} steps x {ens}: ours {ours.wall:.2f} s, reference {refrow.wall:.2f} s "
              f"({refrow.wall / ours.wall:.2f}x)", flush=True)
    print()
    print(format_table(rows, args.height, args.width, device, args.threads))
    print()
    for steps, ens, dmax, dmean in diffs:
        print(f"{steps}x{ens}: |ours - reference| normalised depth (same noise): max {dmax:.4f}, mean {dmean:.4f}")
    worst = min(rows[i + 1].wall / rows[i].wall for i in range(0, len(rows), 2))
    ok = worst >= args.min_speedup
    print(f"min speed-up reference/ours = {worst:.2f} ({'>=' if ok else '<'} {args.min_speedup})")
    return 0 if ok else 1


if __name__ == "__main__":
    from murre import signals

    with signals.cli("rerun the benchmark"):
        sys.exit(main())
