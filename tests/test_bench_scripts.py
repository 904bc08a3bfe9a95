"""The speed scripts cannot rot: their CPU-safe parts run here with tiny models (timings are not checked)."""
from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.helpers.scripts import run_scripts

REPO = Path(__file__).resolve().parents[1]


def _script(name: str):
    key = f"murre_scripts_{name}"
    if key not in sys.modules:
        spec = importlib.util.spec_from_file_location(key, REPO / "scripts" / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[key] = mod  # dataclasses look their module up
        spec.loader.exec_module(mod)
    return sys.modules[key]


def test_release_conditioning_drops_points_at_or_below_d_min():
    """The reference's conditioning is the release's: the whole map clipped and normalised, n <= 0 empty."""
    from murre.depth import bench

    sparse = np.zeros((8, 10), np.float32)
    pts = {(1, 1): 5.0, (1, 8): 6.0, (6, 2): 7.0, (6, 7): 8.0, (3, 5): 0.5}  # (3, 5): far below 0.8 x P2
    for (r, c), z in pts.items():
        sparse[r, c] = z
    dense, dist = bench.release_conditioning(sparse, k=3)
    vals = np.array(list(pts.values()), np.float64)
    lo, hi = np.percentile(vals, 2) * 0.8, np.percentile(vals, 98) * 1.2  # numpy, from the formula
    n = lambda z: (min(max(z, lo), hi) - lo) / (hi - lo)  # noqa: E731
    kept = [(r, c) for (r, c), z in pts.items() if n(z) > 0]
    assert (3, 5) not in kept and len(kept) == 4
    for r, c in kept:
        assert dense[r, c] == pytest.approx(n(pts[(r, c)]), abs=1e-6) and dist[r, c] == 0
    # the dropped point's pixel is filled from its 3 nearest kept points, inverse-distance weighted
    d = np.array([np.hypot(r - 3, c - 5) for r, c in kept])
    nn = np.argsort(d)[:3]
    want = sum(n(pts[kept[i]]) / d[i] for i in nn) / sum(1 / d[i] for i in nn)
    assert dense[3, 5] == pytest.approx(want, rel=1e-5) and dist[3, 5] > 0


def test_bench_inference_cpu_options_and_train_scripts(tmp_path):
    """Three bench scripts' command lines in one child process (one start-up, not three; bench_inference first,
    since its numbers are compared):

    * bench_inference, the acceptance benchmark end to end (tiny models): the release-style reference (batch 1,
      re-encoding per member, per-pixel KD-tree conditioning) computes what the pipeline computes, on the same
      noise;
    * bench_cpu_options runs every variant kind;
    * bench_train's smoke run (tiny model, every option at once) writes its JSON."""
    out_json = tmp_path / "bench.json"
    out, cpu, train = run_scripts([
        ("bench_inference", ["--tiny", "--height", "24", "--width", "32", "--configs", "2x3", "1x1:lcm", "--repeats", "1",
                             "--threads", "1", "--min-speedup", "0", "--dtype", "fp32"]),
        ("bench_cpu_options", ["--tiny", "--height", "16", "--width", "16", "--ensemble", "2", "--repeats", "1",
                               "--threads", "1", "--variants", "eager", "cl", "math+cl", "cl+jit", "bf16"]),
        ("bench_train", ["--model", "tiny", "--configs", "bf16+cl+gc+ema", "--height", "32", "--width", "32",
                         "--steps", "1", "--threads", "1", "--json", out_json]),
    ], tmp_path)
    # bench_inference
    assert "CPU: " in out and "code path:" in out and "| reference | ddim | 2 | 3 | 1 |" in out
    assert "| ours | lcm | 1 | 1 | 1 |" in out and out.count("round 1: ours ") == 2  # per-round progress
    rows = [line.split("|") for line in out.splitlines() if line.startswith(("| ours |", "| reference |"))]
    assert len(rows) == 4 and all(float(r[14]) >= 0 and float(r[15]) >= 0 for r in rows)  # FLOPs counted
    # each phase's rate beside the measured fp32 peak, printed with the CPU model and its SIMD level
    assert "measured fp32 peak" in out and ("AVX" in out or "SIMD" in out or "no AVX2" in out)
    table = [line for line in out.splitlines() if line.startswith("| method |")]
    assert table and table[0].split("|")[18:22] == [" encode GFLOP/s ", " denoise GFLOP/s ", " decode GFLOP/s ",
                                                    " % of fp32 peak "]
    for r in rows:
        for cell in r[18:21]:  # "12.3 (8 %)"
            g, share = cell.split()[0], cell.split("(")[1].split()[0]
            assert float(g) > 0 and float(share) >= 0
        assert float(r[21]) >= 0
    # equal up to float32 rounding and KNN distance ties (broken differently by the two densifications)
    lines = [line for line in out.splitlines() if "|ours - reference|" in line]
    dmax = [float(line.split("max ")[1].split(",")[0]) for line in lines]
    dmean = [float(line.split("mean ")[1]) for line in lines]
    assert len(lines) == 2 and max(dmax) < 1e-2 and max(dmean) < 1e-3, lines
    # bench_cpu_options
    for phase in ("encode", "unet", "decode"):
        assert f"| {phase} | 1 | eager |" in cpu and f"| {phase} | 1 | math+cl |" in cpu
        assert f"| {phase} | 1 | cl+jit |" in cpu
    assert "| decode | 2 | bf16 |" in cpu
    # bench_train
    res = json.loads(out_json.read_text())
    assert res[0]["samples_per_s"] > 0 and res[0]["peak_mem_gb"] > 0
    assert "samples/s" in train


def test_bench_gpu_script_cpu_parts():
    """scripts/bench_gpu.sh --tiny: the GPU run's commands (inference bf16 + fp16 at (steps, members) and
    1-step LCM, training steps) on the CPU with tiny models."""
    env = {**os.environ, "PYTHON": sys.executable}
    r = subprocess.run(["bash", str(REPO / "scripts" / "bench_gpu.sh"), "--tiny"], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-3000:])
    out = r.stdout
    for dtype in ("bfloat16", "float16"):
        assert f"| ours | ddim | 2 | 2 | 2 | {dtype}" in out and f"| ours | lcm | 1 | 1 | 1 | {dtype}" in out
    train = [line for line in out.splitlines() if "samples/s" in line and "peak" in line]
    assert len(train) == 1 and train[0].split()[0] == "bf16", train
    assert "bench_gpu.sh (tiny) finished" in out


@pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is present")
def test_bench_gpu_script_says_when_there_is_no_gpu():
    env = {**os.environ, "PYTHON": sys.executable}
    r = subprocess.run(["bash", str(REPO / "scripts" / "bench_gpu.sh")], cwd=REPO, env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and "no CUDA GPU" in r.stderr and "--tiny" in r.stderr


def test_bench_fusion_and_conditioning_print_work_and_rates(tmp_path):
    """bench_fusion's room mode and bench_conditioning at toy sizes: the tables carry each stage's work and
    rate beside its time, and the machine line.  Longer than most tests (39 s on the 2-core machine at load
    8): the room mode runs each fusion in a fresh process (its peak RSS), and each imports torch and Open3D."""
    out, cond = run_scripts([  # one child process for both scripts (one start-up)
        ("bench_fusion", ["--views", "6", "--width", "48", "--height", "36", "--voxel", "0.15", "--methods", "tsdf",
                          "points"]),
        ("bench_conditioning", ["--height", "24", "--width", "32", "--points", "30", "--repeats", "2"]),
    ], tmp_path)
    assert "CPU: " in out and "load " in out
    rows = {line.split("|")[2].strip(): line.split("|") for line in out.splitlines() if line.startswith("| 6 |")}
    assert set(rows) == {"tsdf", "points"}
    assert "voxels" in rows["tsdf"][8] and "px/s" in rows["tsdf"][9]
    assert "px checked" in rows["points"][8] and "px/s" in rows["points"][9]
    assert rows["points"][10].strip().endswith("points")
    assert "CPU: " in cond and "total px/s" in cond
    lines = [line for line in cond.splitlines() if line.strip().endswith("x") and "uniform" in line]
    assert len(lines) == 1 and "px/s" not in lines[0]  # the rate cell is a number with an SI prefix
