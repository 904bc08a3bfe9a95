"""Profile of the three model phases of one view on this CPU under each runtime option, to choose defaults
(``scripts/bench_cpu_options.py`` parses the arguments and prints the table).

Full-size SD2 UNet (13 input channels) and SD VAE with random weights (nothing is downloaded), at the shapes one
view of ``height`` x ``width`` with ``ensemble`` members gives:

* ``encode``: the VAE encoder on one image (ours runs it twice per view: image and densified depth);
* ``unet``:   one UNet evaluation of the whole ensemble (batch E) and of one member (batch 1);
* ``decode``: the VAE decoder on one member (batch 1) and on the whole ensemble (batch E).

Variants (combine with ``+``): ``eager`` (float32, contiguous), ``cl`` (channels-last weights and activations),
``compile`` (``torch.compile``, inductor C++ backend), ``freeze`` (inductor freezing: weights folded and
pre-packed for oneDNN, needs ``compile``), ``jit`` (TorchScript trace + freeze with oneDNN graph fusion,
``torch.jit.enable_onednn_fusion``: the other way to fuse convolutions with their element-wise neighbours;
excludes ``compile``), ``math`` (SDPA math kernel instead of the default CPU flash kernel), ``bf16`` (bfloat16
weights and activations).  Calls of all variants are interleaved, repeat after repeat, so load from other
processes affects them alike; the table gives the median (fastest in brackets) and, for compiled variants, the
compile time of the first call.

:func:`profile` sets process-wide state (torch's thread count, flushed denormals, dynamo's static shapes): run
it in a process of its own.
"""
from __future__ import annotations

import copy
import gc
import os
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch
from diffusers import AutoencoderKL, UNet2DConditionModel
from torch.nn.attention import SDPBackend, sdpa_kernel

from murre.depth.model.configs import SD2_TEXT_TOKENS, sd2_unet_config, sd_vae_config
from murre.depth.model.runtime import detect_cpu
from murre.depth.model.tiny import TINY_MAX_TOKENS, tiny_unet_config, tiny_vae_config

__all__ = ["OPTIONS", "DEFAULT_VARIANTS", "PHASES", "parse_variant", "Variant", "time_variants", "cpu_line",
           "PhaseProfile", "profile", "table"]

OPTIONS = ("eager", "cl", "compile", "freeze", "jit", "math", "bf16")


def parse_variant(v: str) -> dict:
    parts = set(v.split("+"))
    unknown = parts - set(OPTIONS)
    if unknown:
        raise ValueError(f"variant {v!r}: unknown options {sorted(unknown)} (use {', '.join(OPTIONS)})")
    if "freeze" in parts and "compile" not in parts:
        raise ValueError(f"variant {v!r}: freeze needs compile")
    if "jit" in parts and "compile" in parts:
        raise ValueError(f"variant {v!r}: jit and compile exclude each other")
    return {o: o in parts for o in OPTIONS}


def sdpa_context(math: bool):
    if not math:
        return nullcontext()
    return sdpa_kernel([SDPBackend.MATH])


class _Traced(torch.nn.Module):
    """A phase function as a module (for ``torch.jit.trace``; the model is a submodule, so freezing folds it)."""

    def __init__(self, module: torch.nn.Module, fn_of_module):
        super().__init__()
        self.model = module
        self._fn = fn_of_module(module)

    def forward(self, *xs):
        return self._fn(*xs)


class Variant:
    """One runtime option set applied to one module (copied when its dtype/layout differs)."""

    def __init__(self, name: str, module: torch.nn.Module, fn_of_module, cache: dict):
        self.name = name
        self.opts = parse_variant(name)
        dtype = torch.bfloat16 if self.opts["bf16"] else torch.float32
        fmt = torch.channels_last if self.opts["cl"] else torch.contiguous_format
        key = (dtype, fmt)
        if key not in cache:  # one copy per (dtype, layout), shared by eager and compiled variants
            m = copy.deepcopy(module) if cache else module
            torch.nn.Module.to(m, dtype=dtype)
            torch.nn.Module.to(m, memory_format=fmt)
            cache[key] = m
        self.module = cache[key]
        self.dtype, self.fmt = dtype, fmt
        fn = fn_of_module(self.module)
        if self.opts["compile"]:
            fn = torch.compile(fn, options={"freezing": True} if self.opts["freeze"] else None)
        self.fn = fn
        self.fn_of_module = fn_of_module
        self.traced: dict = {}
        self.compile_s: float | None = None

    def __call__(self, *xs):
        xs = [x.to(self.dtype).contiguous(memory_format=self.fmt) if x.dim() == 4 else x.to(self.dtype) for x in xs]
        with sdpa_context(self.opts["math"]):
            if not self.opts["jit"]:
                return self.fn(*xs)
            key = tuple(tuple(x.shape) for x in xs)
            before = torch.jit.onednn_fusion_enabled()
            torch.jit.enable_onednn_fusion(True)  # a process-wide switch: on for this call only
            try:
                if key not in self.traced:  # TorchScript trace + freeze, oneDNN graph fusion on
                    with torch.no_grad():
                        self.traced[key] = torch.jit.freeze(torch.jit.trace(
                            _Traced(self.module, self.fn_of_module).eval(), tuple(xs), check_trace=False))
                        for _ in range(2):  # the profiling executor optimises after two runs
                            self.traced[key](*xs)
                return self.traced[key](*xs)
            finally:
                torch.jit.enable_onednn_fusion(before)


def time_variants(variants: list[Variant], inputs: tuple, repeats: int, log) -> dict[str, list[float]]:
    times: dict[str, list[float]] = {v.name: [] for v in variants}
    for v in variants:  # first call: compiles (compiled variants), warms oneDNN's caches
        t0 = time.perf_counter()
        v(*inputs)
        first = time.perf_counter() - t0
        if v.opts["compile"] or v.opts["jit"]:
            t0 = time.perf_counter()
            v(*inputs)
            v.compile_s = first - (time.perf_counter() - t0)
        log(f"    {v.name}: first call {first:.1f} s")
    for r in range(repeats):
        for v in variants:
            t0 = time.perf_counter()
            v(*inputs)
            times[v.name].append(time.perf_counter() - t0)
        log(f"    repeat {r + 1}: " + ", ".join(f"{k} {t[-1]:.2f}" for k, t in times.items()))
    return times


def cpu_line() -> str:
    return detect_cpu().describe()


DEFAULT_VARIANTS = ("eager", "cl", "compile", "compile+cl", "compile+cl+freeze")
PHASES = ("encode", "unet", "decode")


@dataclass
class PhaseProfile:
    """What :func:`profile` measures: the view, the ensemble, the variants (the first is the table's baseline),
    the phases and call shapes (``1``: one member, ``E``: the ensemble)."""
    height: int = 256
    width: int = 320
    ensemble: int = 3
    variants: Sequence[str] = DEFAULT_VARIANTS
    phases: Sequence[str] = PHASES
    batches: Sequence[str] = ("1", "E")
    repeats: int = 3
    threads: int = field(default_factory=lambda: os.cpu_count() or 1)  # torch's threads
    tiny: bool = False  # tiny random models (a smoke test)
    text_tokens: int | None = None  # empty-prompt tokens (default: 2, the unpadded empty prompt; 8 tiny)
    seed: int = 0


def profile(p: PhaseProfile, log: Callable[[str], None] = print) -> tuple[list[tuple], dict]:
    """Every (phase, call shape, variant): ``(phase, batch, variant, median s, fastest s, compile s | None)`` rows
    and the shapes (``H``, ``W`` padded, latent ``h``, ``w``, ``E``) for the table's header."""
    for v in p.variants:
        parse_variant(v)
    torch.set_num_threads(p.threads)
    torch.set_flush_denormal(True)
    torch._dynamo.config.automatic_dynamic_shapes = False  # one static graph per input shape
    torch.manual_seed(p.seed)
    log(f"CPU: {cpu_line()}; {p.threads} threads")
    ucfg, vcfg = (tiny_unet_config(), tiny_vae_config()) if p.tiny else (sd2_unet_config(), sd_vae_config())
    tokens = p.text_tokens or (TINY_MAX_TOKENS if p.tiny else SD2_TEXT_TOKENS)
    f = 2 ** (len(vcfg["block_out_channels"]) - 1)
    mult = f * 2 ** (len(ucfg["block_out_channels"]) - 1)
    H, W = (-(-p.height // mult) * mult, -(-p.width // mult) * mult)
    h, w, E, L = H // f, W // f, p.ensemble, vcfg["latent_channels"]
    g = torch.Generator().manual_seed(p.seed)
    rows = []
    for phase in p.phases:
        log(f"{phase}:")
        if phase == "unet":
            base = UNet2DConditionModel(**ucfg).eval()
            emb = torch.randn((1, tokens, ucfg["cross_attention_dim"]), generator=g)
            fn_of = lambda m: (lambda x, e: m(x, 500, encoder_hidden_states=e, return_dict=False)[0])  # noqa: E731
            shapes = [(E, (torch.randn((E, ucfg["in_channels"], h, w), generator=g), emb.expand(E, -1, -1))),
                      (1, (torch.randn((1, ucfg["in_channels"], h, w), generator=g), emb))]
        else:
            base = AutoencoderKL(**vcfg).eval()
            if phase == "encode":
                fn_of = lambda m: (lambda x: m.encode(x).latent_dist.mean)  # noqa: E731
                shapes = [(1, (torch.rand((1, 3, H, W), generator=g) * 2 - 1,))]
            else:
                fn_of = lambda m: (lambda z: m.decode(z).sample)  # noqa: E731
                shapes = [(1, (torch.randn((1, L, h, w), generator=g),)),
                          (E, (torch.randn((E, L, h, w), generator=g),))]
        with torch.inference_mode():
            cache: dict = {}
            variants = [Variant(v, base, fn_of, cache) for v in p.variants]
            for batch, inputs in shapes:
                if ("1" if batch == 1 else "E") not in p.batches and not (batch == 1 and E == 1):
                    continue
                log(f"  batch {batch}, input {tuple(inputs[0].shape)}")
                times = time_variants(variants, inputs, p.repeats, log)
                for v in variants:
                    t = np.asarray(times[v.name])
                    rows.append((phase, batch, v.name, float(np.median(t)), float(t.min()), v.compile_s))
                    v.compile_s = None
        del variants, cache, base
        gc.collect()
        torch._dynamo.reset()

    return rows, {"H": H, "W": W, "h": h, "w": w, "E": E}


def table(p: PhaseProfile, rows: Sequence[tuple], shapes: dict) -> list[str]:
    """The header line and the markdown table of :func:`profile`'s rows (``vs eager``: against the first variant)."""
    lines = [f"CPU: {cpu_line()}; {p.threads} threads; view {p.height}x{p.width} (padded {shapes['H']}x{shapes['W']}), "
             f"latent {shapes['h']}x{shapes['w']}, ensemble {shapes['E']}; median of {p.repeats} interleaved repeats (fastest)",
             "| phase | batch | variant | s / call | s / member | vs eager | compile s |",
             "|---|---|---|---|---|---|---|"]
    for phase, batch, name, med, best, comp in rows:
        eager = next((r[3] for r in rows if r[:2] == (phase, batch) and r[2] == p.variants[0]), med)
        lines.append(f"| {phase} | {batch} | {name} | {med:.2f} ({best:.2f}) | {med / batch:.2f} | {eager / med:.2f}x "
                     f"| {'' if comp is None else f'{comp:.0f}'} |")
    return lines
