"""Depth-stage benchmarks (``scripts/bench_inference.py`` and ``scripts/bench_conditioning.py`` parse the
arguments and call these).

* Inference (:func:`run_inference_benchmark`): Murre per view, this pipeline against the release's CPU
  behaviour (see the script's docstring), with each phase's time, FLOPs (torch's ``FlopCounterMode``:
  encode = the VAE encoder, denoise = the UNet, decode = the VAE decoder), achieved GFLOP/s and its share
  of this CPU's fp32 peak, measured once per run (:func:`murre.core.bench.measure_fp32_peak`).
* Conditioning (:func:`run_conditioning_benchmark`): ms per view of the normalisation + KNN densification
  + distance map, pixels per second, next to the release's per-pixel KD-tree query.
"""
from __future__ import annotations

import copy
import threading
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch

from murre.core.bench import machine_line, measure_fp32_peak, si
from murre.core.memory import rss_bytes
from murre.depth.conditioning import build_conditioning, distance_map, normalization_of_values
from murre.depth.knn import knn_densify, knn_densify_reference
from murre.depth.model.codec import decode_depth
from murre.depth.model.configs import SD2_TEXT_TOKENS, ddim_scheduler_config, sd2_unet_config, sd_vae_config
from murre.depth.model.runtime import detect_cpu, resolve_device
from murre.depth.model.tiny import TINY_MAX_TOKENS, tiny_unet_config, tiny_vae_config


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
        else:
            self._start = self.peak = rss_bytes()
            self._thread = threading.Thread(target=self._sample, daemon=True)
            self._thread.start()
        return self

    def _sample(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, rss_bytes())
            self._stop.wait(0.005)

    def __exit__(self, *exc):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            self.peak = torch.cuda.max_memory_allocated(self.device)
        elif hasattr(self, "_thread"):
            self._stop.set()
            self._thread.join()
            self.peak = max(self.peak, rss_bytes()) - self._start
        return False


def weight_bytes(pipe) -> int:
    return sum(p.numel() * p.element_size() for m in (pipe.unet, pipe.vae) for p in m.parameters())


#: the pipeline's phases and the top-level modules FlopCounterMode names for them
PHASE_MODULES = {"encode": "Encoder", "denoise": "UNet2DConditionModel", "decode": "Decoder"}


def count_flops(fn) -> tuple[float, dict[str, float], object]:
    """(total FLOPs, FLOPs per phase (encode: the VAE encoder, denoise: the UNet, decode: the VAE decoder),
    fn's result), counted with torch's FlopCounterMode."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc:
        out = fn()
    per_module = fc.get_flop_counts()
    phases = {ph: float(sum(per_module.get(mod, {}).values())) for ph, mod in PHASE_MODULES.items()}
    return float(fc.get_total_flops()), phases, out


def build_models(tiny: bool, seed: int):
    from diffusers import AutoencoderKL, DDIMScheduler, UNet2DConditionModel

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

    norm = normalization_of_values(sparse[sparse > 0])
    n = ((np.clip(sparse, norm.d_min, norm.d_max) - norm.d_min) / norm.range).astype(np.float32)
    valid = n > 0
    return knn_densify_reference(n, valid, k=k), distance_map(valid)


def reference_predict(ref, image, sparse, steps: int, ensemble: int, noise: torch.Tensor, clock_device):
    """The release's CPU behaviour on fp32 contiguous modules: its conditioning (per-pixel KD-tree), then
    for every member: VAE-encode image and condition, denoise alone (batch 1), decode."""
    from murre.depth.pipeline import _Clock, ensemble_median, image_to_tensor, pad_to_multiple, unpad  # lazy: diffusers, tqdm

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
    phase_flops: dict = field(default_factory=dict)  # encode / denoise / decode FLOPs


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
    counted = {name: count_flops(fn)[:2] if flops else (float("nan"), {}) for name, fn in flop_fns.items()}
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
                        peak, counted[name][0], scheduler, counted[name][1]))
    diff = None
    if reference:
        d = np.abs(results[0] - results[1])
        diff = (float(d.max()), float(d.mean()))
    return rows, diff


def _phase_rate(r: Row, phase: str, peak_gflops: float | None) -> str:
    """``GFLOP/s (share of the fp32 peak)`` of one phase of a row."""
    f, t = r.phase_flops.get(phase), r.times.get(phase, 0.0)
    if not f or not t > 0:
        return "n/a"
    g = f / t / 1e9
    return f"{g:.1f}" + (f" ({100 * g / peak_gflops:.0f} %)" if peak_gflops else "")


def format_table(rows: list[Row], header: str, peak_gflops: float | None = None) -> str:
    """The results table; the last columns give each phase's achieved GFLOP/s and its share of the
    measured fp32 peak ``peak_gflops`` (None: not measured, e.g. on a GPU)."""
    lines = [header,
             "| method | sched. | steps | ens | batch | runtime | prepare s | encode s | denoise s | decode s "
             "| wall s | first call s | peak mem GB | GFLOP | TFLOP/s | ref/ours | CPU PSI % | encode GFLOP/s "
             "| denoise GFLOP/s | decode GFLOP/s | % of fp32 peak |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    ours = None
    for r in rows:
        t = r.times
        if r.method == "ours":
            ours = r
        speed = f"{r.wall / ours.wall:.2f}" if r.method == "reference" and ours is not None else ""
        psi = "n/a" if t.get("psi") is None else f"{t['psi']:.0f}"
        share = (f"{100 * r.flops / r.wall / 1e9 / peak_gflops:.0f}" if peak_gflops and np.isfinite(r.flops)
                 else "n/a")
        gflop, tflops = ("n/a", "n/a") if not np.isfinite(r.flops) else (f"{r.flops / 1e9:.0f}",
                                                                        f"{r.flops / r.wall / 1e12:.3f}")
        lines.append(f"| {r.method} | {r.scheduler} | {r.steps} | {r.ensemble} | {r.batch} | {r.runtime} "
                     f"| {t.get('prepare', 0):.2f} | {t.get('encode', 0):.2f} | {t.get('denoise', 0):.2f} "
                     f"| {t.get('decode', 0):.2f} | {r.wall:.2f} | {r.first:.1f} | {r.peak / 2**30:.2f} "
                     f"| {gflop} | {tflops} | {speed} | {psi} | {_phase_rate(r, 'encode', peak_gflops)} "
                     f"| {_phase_rate(r, 'denoise', peak_gflops)} | {_phase_rate(r, 'decode', peak_gflops)} "
                     f"| {share} |")
    return "\n".join(lines)


def torch_machine_line(device: torch.device, threads: int) -> str:
    line = f"torch {torch.__version__}; CPU: {detect_cpu().describe()}; {threads} threads"
    if device.type == "cuda":
        p = torch.cuda.get_device_properties(device)
        line += f"; GPU: {p.name} ({p.total_memory / 2**30:.0f} GiB)"
    return line


def default_min_speedup(device: torch.device) -> float:
    """The targets of the release comparison (256x320, 2 steps x 3 members): 4x on AMX CPUs, 2x on other
    CPUs; no target elsewhere."""

    if device.type != "cpu":
        return 0.0
    return 4.0 if detect_cpu().kind == "amx" else 2.0


def run_inference_benchmark(args) -> int:
    """The inference benchmark of ``scripts/bench_inference.py`` (``args``: its parsed arguments); prints as
    it goes and returns the exit code (1: speed-up below the target)."""
    from murre.depth.pipeline import MurrePipeline  # lazy: diffusers, tqdm

    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", module=r"murre\.align")  # alignment fallbacks: random weights, random depth
    if not args.keep_denormals:
        torch.set_flush_denormal(True)  # same setting for both methods
    device = resolve_device(args.device)
    configs = [parse_config(c) for c in args.configs]  # checked by the script

    t0 = time.perf_counter()
    unet, vae, scheduler, emb = build_models(args.tiny, args.seed)  # float32 masters on the CPU
    opt = lambda v: None if v == "auto" else v == "on"  # noqa: E731
    ref = None
    header = torch_machine_line(device, args.threads)
    print(header, flush=True)
    peak_gflops = None
    if device.type == "cpu":  # measured once per run, on the threads the pipeline gets
        peak = measure_fp32_peak(*((256, 0.05) if args.tiny else (2048, 1.0)))
        peak_gflops = peak.gflops
        print(f"{machine_line()}; {peak.describe()}", flush=True)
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
                             f"interleaved runs", peak_gflops))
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




# ------------------------------------------------------------------------------------------ conditioning
def sparse_points(H, W, n, layout, rng):
    if layout == "uniform":
        idx = rng.choice(H * W, n, replace=False)
        ys, xs = np.divmod(idx, W)
    else:  # SfM-like: points clustered on textured regions
        c = rng.uniform([0, 0], [W, H], (40, 2))
        p = np.round(c[rng.integers(0, 40, n)] + rng.normal(0, 0.06 * W, (n, 2))).astype(int)
        p = np.clip(p, 0, [W - 1, H - 1])
        xs, ys = p[:, 0], p[:, 1]
    depth = np.zeros((H, W), np.float32)
    depth[ys, xs] = rng.uniform(1.0, 10.0, xs.size)
    return depth


def time_interleaved(fns, repeats, reference_every=3):
    """Median and minimum ms of each function, the functions interleaved; 'reference' runs every few repeats."""
    for fn in fns.values():
        fn()
    times = {name: [] for name in fns}
    for r in range(repeats):
        for name, fn in fns.items():
            if name == "reference" and r % reference_every:
                continue
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: (1e3 * float(np.median(ts)), 1e3 * float(np.min(ts))) for name, ts in times.items()}


def run_conditioning_benchmark(height: int, width: int, points, k: int = 3, repeats: int = 15,
                               reference: bool = True) -> None:
    """Print the conditioning table: per point count and layout, the median (fastest) ms per view of
    ``build_conditioning`` (total), its two maps alone (knn, dist) and the release's KD-tree query, with the
    pixels per second of the total (the work: every pixel of the view gets a value and a distance)."""

    rng = np.random.default_rng(0)
    px = height * width
    print(f"conditioning at {width}x{height} ({si(px)}px per view), k={k}; {machine_line()}; median (fastest) of "
          f"{repeats} interleaved runs, ms per view")
    hdr = (f"{'points':>7} {'layout':>9} | {'total':>13} {'total px/s':>12} {'knn':>13} {'dist':>11} | "
           f"{'reference knn':>15} {'speed-up':>8}")
    print(hdr)
    print("-" * len(hdr))
    for n in points:
        for layout in ("uniform", "clustered"):
            depth = sparse_points(height, width, n, layout, rng)
            valid = depth > 0
            vals = np.where(valid, depth / 10, 0).astype(np.float32)
            fns = {
                "total": lambda: build_conditioning(depth, valid, knn_k=k),
                "knn": lambda: knn_densify(vals, valid, k=k),
                "dist": lambda: distance_map(valid),
            }
            if reference:
                fns["reference"] = lambda: knn_densify_reference(vals, valid, k=k)
            t = time_interleaved(fns, repeats)

            def cell(name, width):
                med, best = t[name]
                return f"{med:{width - 8}.1f} ({best:5.1f})"

            if not reference:
                ref_s, sp = f"{'-':>15}", f"{'-':>8}"
            else:
                ref_s, sp = cell("reference", 15), f"{t['reference'][0] / t['knn'][0]:7.1f}x"
            print(f"{int(valid.sum()):>7} {layout:>9} | {cell('total', 13)} {si(px / (t['total'][0] / 1e3)):>12} "
                  f"{cell('knn', 13)} {cell('dist', 11)} | {ref_s} {sp}", flush=True)
