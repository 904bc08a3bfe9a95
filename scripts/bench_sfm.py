#!/usr/bin/env python
"""What the SfM defaults do downstream: per scene and option value, sparse points, densified-depth error and
the KNN-baseline mesh's F-score, and whether each default is within 1 % F / 2 % AbsRel of the best value.

    python scripts/bench_sfm.py [--scenes fountain redkitchen temple dtu3 dtu10 synthetic synthetic3]
                                [--matchers sift dense] [--knobs KNOB ...] [--data ../shared/data]
                                [--work DIR] [--rerun] [--json OUT.json]

The measurement is murre.reconstruct.bench_sfm (scenes, sweeps, metrics: see its docstring).  Each run is a full
reconstruction with the KNN baseline depth; give ``--work`` to keep the SfM caches and the per-run results
(a rerun measures only what is new).  Prints the CPU and the load beside the tables.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

from murre.core.cli import run_main

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    from murre.reconstruct.bench_sfm import SCENES, SWEEPS, run_bench

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=list(SCENES), choices=SCENES)
    ap.add_argument("--matchers", nargs="+", default=list(SWEEPS), choices=list(SWEEPS))
    ap.add_argument("--knobs", nargs="+", default=None, help="only these knobs (default: every sweep)")
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("MURRE_SHARED_DATA", REPO.parent / "shared" / "data")),
                    help="the shared captures (default: $MURRE_SHARED_DATA, else ../shared/data beside the repository)")
    ap.add_argument("--work", type=Path, default=None, help="scratch folder kept between runs (default: a temporary one)")
    ap.add_argument("--rerun", action="store_true", help="measure again what --work already holds")
    ap.add_argument("--json", type=Path, default=None, help="also write the raw runs here")
    a = ap.parse_args(argv)
    known = {k for s in SWEEPS.values() for k in s}
    bad = sorted(set(a.knobs or ()) - known)
    if bad:
        ap.error(f"unknown knob(s) {', '.join(bad)} (known: {', '.join(sorted(known))})")
    tmp = None
    work = a.work
    if work is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_sfm_")
        work = Path(tmp.name)
    work.mkdir(parents=True, exist_ok=True)
    try:
        out = run_bench(a.scenes, a.data, work, matchers=a.matchers, knobs=a.knobs, rerun=a.rerun)
    finally:
        if tmp is not None:
            tmp.cleanup()
    print(f"\nCPU: {out['cpu']}; load average at start {out['load_start']}, at end {out['load_end']}")
    for name, note in out["scenes"].items():
        print(f"- {name}: {note}")
    print("\n" + out["results_table"])
    print("\nDefaults against the best value per scene (one knob at a time):\n")
    print(out["choice_table"])
    print(f"\nevery default within the bound (F where a reference mesh exists, else AbsRel) on every scene: "
          f"{'yes' if out['all_within_bounds'] else 'NO'}; within both bounds: "
          f"{'yes' if out['all_within_both'] else 'no'}")
    if a.json:
        a.json.write_text(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    run_main(main, "finished runs are kept in --work; rerun the benchmark")
