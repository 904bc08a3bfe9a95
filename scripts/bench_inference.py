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
pressure (Linux PSI) during the reported run, and how far our normalised depth is from the reference's.
Runs of the two methods are interleaved and the median of ``--repeats`` reported, so load from other
processes on a shared machine affects both alike; denormals are flushed for both.

Examples:
    python scripts/bench_inference.py                       # the CPU acceptance run: 256x320, 2 steps x 3
    python scripts/bench_inference.py --device cuda --height 680 --width 1200 --configs 10x5 1x1:lcm \\
        --dtype bf16 --no-reference                          # what scripts/bench_gpu.sh runs
"""
from __future__ import annotations

import argparse
import copy
import os
import threading
import time
import warnings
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

    from murre.depth.model.configs import SD2_TEXT_TOKENS, ddim_scheduler_config, sd2_unet_config, sd_vae_config
    from murre.depth.model.tiny import TINY_MAX_TOKENS, tiny_unet_config, tiny_vae_config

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


def release_conditioning(sparse: np.ndarray, k: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """The release's conditioning of one view (method.md section 4), as it computes it: the whole map
    clipped to (0.8 P2, 1.2 P98) of the valid depths and normalised, every pixel with n <= 0 treated as
    empty, a KD-tree query for every empty pixel (k = 3, inverse-distance weights), OpenCV's distance map.
    Returns (dense, distance), (H, W) float32."""
    from murre.depth.conditioning import distance_map, normalization_of_values
    from murre.depth.knn import knn_densify_reference

    norm = normalization_of_values(sparse[sparse > 0])
    n = ((np.clip(sparse, norm.d_min, norm.d_max) - norm.d_min) / norm.range).astype(np.float32)
    valid = n > 0
    return knn_densify_reference(n, valid, k=k), distance_map(valid)


def reference_predict(ref, image, sparse, steps: int, ensemble: int, noise: torch.Tensor, clock_device):
    """The release's CPU behaviour on fp32 contiguous modules: its conditioning (per-pixel KD-tree), then
    for every member: VAE-encode image and condition, denoise alone (batch 1), decode."""
    from murre.depth.model.codec import decode_depth
    from murre.depth.pipeline import _Clock, ensemble_median, image_to_tensor, pad_to_multiple, unpad

    clock = _Clock(clock_device)
    H, W = sparse.shape
    dense, dist = release_conditioning(sparse, k=ref.config.knn_k)
    m = ref.pad_multiple
    img = pad_to_multiple(image_to_tensor(image)[None] * 2.0 - 1.0, m)
    dense_t = pad_to_multiple(torch.from_numpy(dense)[None, None], m)
    dist_t = pad_to_multiple(torch.from_numpy(dist)[None, None], m)
    clock.lap("prepare")
    preds = []
    for e in range(ensemble):
        cond = ref.encode_conditions(img, dense_t, dist_t, 1)
        clock.lap("encode")
        lat = ref.denoise(cond, noise[e:e + 1], steps)
        clock.lap("denoise")
        preds.append(decode_depth(ref.vae, lat)[:, 0].cpu())
        clock.lap("decode")
    med, _ = ensemble_median(unpad(torch.cat(preds), H, W))
    return med.clamp(0, 1).numpy(), dict(clock.times)


@dataclass
class Row:
    method: str
    steps: int
    ensemble: int
    batch: int
    runtime: str
    wall: float
    first: float
    times: dict
    peak: int
    flops: float
    scheduler: str = "ddim"


def cpu_pressure() -> float | None:
    """Linux CPU pressure (PSI ``some avg10``, %): share of the last 10 s in which runnable tasks waited
    for a CPU; high values mean other processes were competing for the cores."""
    try:
        with open("/proc/pressure/cpu") as f:
            return float(f.readline().split()[1].split("=")[1])
    except (OSError, IndexError, ValueError):
        return None


def parse_config(c: str) -> tuple[int, int, str]:
    """``STEPSxENSEMBLE`` or ``STEPSxENSEMBLE:lcm`` -> (steps, ensemble, scheduler)."""
    body, _, sched = c.lower().partition(":")
    s, e = (int(x) for x in body.split("x"))
    sched = sched or "ddim"
    if sched not in ("ddim", "lcm") or s < 1 or e < 1:
        raise ValueError(c)
    return s, e, sched


def _phase(out, name: str, phase: str) -> float:
    return float((out.timings if name == "ours" else out[1]).get(phase, 0.0))


def run_config(pipe, ref, img, sparse, steps, ensemble, batch, seed, device, repeats: int = 3,
               scheduler: str = "ddim", reference: bool = True,
               flops: bool = True) -> tuple[list[Row], tuple[float, float] | None]:
    """FLOPs counted on eager fp32 runs of both algorithms (unless ``flops`` is false), one warm-up call each (compiles ours when it
    is compiled), then ``repeats`` rounds of (ours, reference), interleaved so both sample the same load on
    a shared machine; each method's median wall time is reported, with the phase times of that run."""
    H, W = sparse.shape
    for p in (pipe, ref):
        if p is not None:
            p.set_scheduler(scheduler)
    noise = torch.randn(pipe.latent_shape(H, W, ensemble, 0), generator=torch.Generator().manual_seed(seed))
    kw = dict(num_inference_steps=steps, ensemble_size=ensemble, processing_resolution=0, batch_size=batch,
              latents=noise, show_progress_bar=False)
    methods = {"ours": (lambda: pipe(img, sparse, **kw), pipe)}
    # a compiled pipeline is counted on its eager twin (the same algorithm: the same FLOPs)
    flop_fns = {"ours": (lambda: ref(img, sparse, **kw)) if pipe.runtime_plan.compile else methods["ours"][0]}
    if reference:
        methods["reference"] = (lambda: reference_predict(ref, img, sparse, steps, ensemble, noise, device), ref)
        flop_fns["reference"] = methods["reference"][0]
    flops = {name: count_flops(fn)[0] if flops else float("nan") for name, fn in flop_fns.items()}
    first = {}
    for name, (fn, _) in methods.items():
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        first[name] = time.perf_counter() - t0
    runs: dict[str, list[tuple]] = {name: [] for name in methods}
    for _ in range(max(1, repeats)):
        for name, (fn, _) in methods.items():
            with PeakMemory(device) as mem:
                t0 = time.perf_counter()
                out = fn()
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                wall = time.perf_counter() - t0
            runs[name].append((wall, out, mem.peak, cpu_pressure()))
        print(f"    round {len(runs['ours'])}: " + ", ".join(  # progress (and the spread) on long CPU runs
            f"{name} {r[-1][0]:.2f} s (encode {_phase(r[-1][1], name, 'encode'):.2f}, denoise "
            f"{_phase(r[-1][1], name, 'denoise'):.2f}, decode {_phase(r[-1][1], name, 'decode'):.2f})"
            for name, r in runs.items()), flush=True)
    rows, results = [], []
    for name, (_, module) in methods.items():
        ordered = sorted(runs[name], key=lambda r: r[0])
        wall, out, _, psi = ordered[(len(ordered) - 1) // 2]  # the median run (lower median)
        peak = max(r[2] for r in runs[name])
        times = dict(out.timings if name == "ours" else out[1])
        times["psi"] = psi
        results.append(out.depth_normalized if name == "ours" else out[0])
        if device.type != "cuda":
            peak += weight_bytes(module)
        plan = module.runtime_plan
        runtime = plan.describe().replace(f"{plan.device}, ", "").split(", CPU code path")[0]
        rows.append(Row(name, steps, ensemble, batch if name == "ours" else 1, runtime, wall, first[name], times,
                        peak, flops[name], scheduler))
    diff = None
    if reference:
        d = np.abs(results[0] - results[1])
        diff = (float(d.max()), float(d.mean()))
    return rows, diff


def format_table(rows: list[Row], header: str) -> str:
    lines = [header,
             "| method | sched. | steps | ens | batch | runtime | prepare s | encode s | denoise s | decode s "
             "| wall s | first call s | peak mem GB | GFLOP | TFLOP/s | ref/ours | CPU PSI % |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    ours = None
    for r in rows:
        t = r.times
        if r.method == "ours":
            ours = r
        speed = f"{r.wall / ours.wall:.2f}" if r.method == "reference" and ours is not None else ""
        psi = "n/a" if t.get("psi") is None else f"{t['psi']:.0f}"
        gflop, tflops = ("n/a", "n/a") if not np.isfinite(r.flops) else (f"{r.flops / 1e9:.0f}",
                                                                        f"{r.flops / r.wall / 1e12:.3f}")
        lines.append(f"| {r.method} | {r.scheduler} | {r.steps} | {r.ensemble} | {r.batch} | {r.runtime} "
                     f"| {t.get('prepare', 0):.2f} | {t.get('encode', 0):.2f} | {t.get('denoise', 0):.2f} "
                     f"| {t.get('decode', 0):.2f} | {r.wall:.2f} | {r.first:.1f} | {r.peak / 2**30:.2f} "
                     f"| {gflop} | {tflops} | {speed} | {psi} |")
    return "\n".join(lines)


def machine_line(device: torch.device, threads: int) -> str:
    from murre.depth.model.runtime import detect_cpu

    line = f"torch {torch.__version__}; CPU: {detect_cpu().describe()}; {threads} threads"
    if device.type == "cuda":
        p = torch.cuda.get_device_properties(device)
        line += f"; GPU: {p.name} ({p.total_memory / 2**30:.0f} GiB)"
    return line


def default_min_speedup(device: torch.device) -> float:
    """The targets of the release comparison (256x320, 2 steps x 3 members): 4x on AMX CPUs, 2x on other
    CPUs; no target elsewhere."""
    from murre.depth.model.runtime import detect_cpu

    if device.type != "cpu":
        return 0.0
    return 4.0 if detect_cpu().kind == "amx" else 2.0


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

    from murre.depth.model.runtime import resolve_device
    from murre.depth.pipeline import MurrePipeline

    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", module=r"murre\.align")  # alignment fallbacks: random weights, random depth
    if not args.keep_denormals:
        torch.set_flush_denormal(True)  # same setting for both methods
    device = resolve_device(args.device)
    configs = []
    for c in args.configs:
        try:
            configs.append(parse_config(c))
        except ValueError:
            ap.error(f"--configs entries must look like 2x3 or 1x1:lcm (steps x ensemble[:scheduler]), got {c!r}")

    t0 = time.perf_counter()
    unet, vae, scheduler, emb = build_models(args.tiny, args.seed)  # float32 masters on the CPU
    opt = lambda v: None if v == "auto" else v == "on"  # noqa: E731
    ref = None
    header = machine_line(device, args.threads)
    print(header, flush=True)
    img, sparse = make_inputs(args.height, args.width, args.seed)
    rows, diffs = [], []
    for dtype in args.dtype:
        pipe = MurrePipeline(unet=copy.deepcopy(unet), vae=copy.deepcopy(vae), scheduler=copy.deepcopy(scheduler),
                             empty_text_embedding=emb)
        pipe.set_runtime(device, dtype, channels_last=opt(args.channels_last), compile=opt(args.compile),
                         decode_batch_size=args.decode_batch_size)
        if ref is None and (not args.no_reference or pipe.runtime_plan.compile):
            # the reference, or the eager twin a compiled pipeline's FLOPs are counted on
            ref = MurrePipeline(unet=copy.deepcopy(unet), vae=copy.deepcopy(vae), scheduler=copy.deepcopy(scheduler),
                                empty_text_embedding=emb)
            ref.set_runtime(device, "fp32", channels_last=False, compile=False, decode_batch_size=1)
        nparams = sum(p.numel() for p in pipe.unet.parameters()) / 1e6
        msg = (f"{'tiny' if args.tiny else 'SD2-size'} UNet ({nparams:.0f} M params) + VAE ready after "
               f"{time.perf_counter() - t0:.1f} s; ours: {pipe.runtime_plan.describe()}")
        if not args.no_reference:
            msg += (f"; reference: {ref.runtime_plan.describe()}, batch 1, image and condition re-encoded per "
                    f"member, per-pixel KD-tree conditioning")
        print(msg, flush=True)
        for steps, ens, sched in configs:
            batch = args.batch_size or ens
            got, diff = run_config(pipe, ref, img, sparse, steps, ens, batch, args.seed, device, args.repeats,
                                   sched, reference=not args.no_reference, flops=not args.no_flops)
            rows += got
            diffs.append((steps, ens, sched, diff))
            msg = f"  {got[0].runtime}, {steps} steps x {ens} ({sched}): ours {got[0].wall:.2f} s"
            if diff is not None:
                msg += f", reference {got[1].wall:.2f} s ({got[1].wall / got[0].wall:.2f}x)"
            print(msg, flush=True)
        del pipe
        if device.type == "cuda":
            torch.cuda.empty_cache()
    print()
    print(format_table(rows, f"{header}; {args.height}x{args.width} per view; median of {args.repeats} "
                             f"interleaved runs"))
    print()
    if args.no_reference:
        return 0
    for steps, ens, sched, (dmax, dmean) in diffs:
        print(f"{steps}x{ens} ({sched}): |ours - reference| normalised depth (same noise): max {dmax:.4f}, "
              f"mean {dmean:.4f}")
    target = default_min_speedup(device) if args.min_speedup is None else args.min_speedup
    pairs = [(rows[i], rows[i + 1]) for i in range(0, len(rows), 2)]
    worst = min(r.wall / o.wall for o, r in pairs)
    ok = worst >= target
    print(f"min speed-up reference/ours = {worst:.2f} ({'>=' if ok else '<'} target {target:g})")
    return 0 if ok else 1


if __name__ == "__main__":
    from murre.core.cli import run_main

    run_main(main, "rerun the benchmark")
