#!/usr/bin/env python
"""Profile the three model phases of one view on this CPU under each runtime option, to choose defaults.

Full-size SD2 UNet (13 input channels) and SD VAE with random weights (nothing is downloaded), at the
shapes one view of ``--height`` x ``--width`` with ``--ensemble`` members gives:

* ``encode``: the VAE encoder on one image (ours runs it twice per view: image and densified depth);
* ``unet``:   one UNet evaluation of the whole ensemble (batch E) and of one member (batch 1);
* ``decode``: the VAE decoder on one member (batch 1) and on the whole ensemble (batch E).

Variants (combine with ``+``): ``eager`` (float32, contiguous), ``cl`` (channels-last weights and
activations), ``compile`` (``torch.compile``, inductor C++ backend), ``freeze`` (inductor freezing:
weights folded and pre-packed for oneDNN, needs ``compile``), ``jit`` (TorchScript trace + freeze with
oneDNN graph fusion, ``torch.jit.enable_onednn_fusion``: the other way to fuse convolutions with their
element-wise neighbours; excludes ``compile``), ``math`` (SDPA math kernel instead of the default CPU flash
kernel), ``bf16`` (bfloat16 weights and activations).  Calls of all variants are
interleaved, repeat after repeat, so load from other processes affects them alike; the table gives the
median (fastest in brackets) and, for compiled variants, the compile time of the first call.

    python scripts/bench_cpu_options.py --variants eager cl compile+cl compile+cl+freeze
    ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2 python scripts/bench_cpu_options.py

(the second line restricts every kernel library to AVX2 to measure an AVX2-only CPU's code path).
The logic: murre/depth/bench_cpu.py.
"""
from __future__ import annotations

import argparse

from murre.core.cli import run_main
from murre.depth.bench_cpu import DEFAULT_VARIANTS, PHASES, PhaseProfile, parse_variant, profile, table


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    d = PhaseProfile()
    ap.add_argument("--height", type=int, default=d.height)
    ap.add_argument("--width", type=int, default=d.width)
    ap.add_argument("--ensemble", type=int, default=d.ensemble)
    ap.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS))
    ap.add_argument("--phases", nargs="+", default=list(PHASES), choices=PHASES)
    ap.add_argument("--batches", nargs="+", default=list(d.batches), choices=["1", "E"],
                    help="which call shapes to time: one member (1) and/or the whole ensemble (E)")
    ap.add_argument("--repeats", type=int, default=d.repeats)
    ap.add_argument("--threads", type=int, default=d.threads)
    ap.add_argument("--tiny", action="store_true", help="tiny random models (smoke test of the script)")
    ap.add_argument("--text-tokens", type=int, default=None, help="empty-prompt tokens (default: 2, the unpadded empty prompt; 8 tiny)")
    ap.add_argument("--seed", type=int, default=d.seed)
    args = ap.parse_args(argv)
    for v in args.variants:
        try:
            parse_variant(v)
        except ValueError as e:
            ap.error(str(e))
    p = PhaseProfile(height=args.height, width=args.width, ensemble=args.ensemble, variants=args.variants,
                     phases=args.phases, batches=args.batches, repeats=args.repeats, threads=args.threads,
                     tiny=args.tiny, text_tokens=args.text_tokens, seed=args.seed)
    log = lambda s: print(s, flush=True)  # noqa: E731
    rows, shapes = profile(p, log)
    log("")
    for line in table(p, rows, shapes):
        log(line)
    return 0


if __name__ == "__main__":
    run_main(main, "rerun the benchmark")
