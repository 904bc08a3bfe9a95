"""The depth stage across processes on accelerate's state: 2 CPU processes under ``accelerate launch`` (gloo)
write files byte-identical to one process, rank 0 fuses after the barrier, a killed rank's run resumes; the
same for scripts/predict_depth.py with a tiny Murre checkpoint.  A failure on any rank reaches every rank:
rank 0's input error before the first meeting point, another rank's error mid-stage, a rank that stops
answering (``depth.barrier_timeout_s``); these run as two plain processes with the launch environment set
(as ``srun`` starts them: no agent that kills the others when one exits)."""
from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from murre.reconstruct import load_config, reconstruct
from murre.scene.synthetic import SyntheticSceneConfig, generate_scene

REPO = Path(__file__).resolve().parents[1]
FAST = ["progress=false", "report.enabled=false", "evaluation.enabled=false", "fusion=coarse", "fusion.method=points"]
ACCELERATE = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", "2",
              "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no"]


def _port() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return str(s.getsockname()[1])


def _launch(script, *args, timeout=300):
    env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
           "CUDA_VISIBLE_DEVICES": "", "OMP_NUM_THREADS": "1"}
    cmd = ACCELERATE + ["--main_process_port", _port(), str(script), *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)


@pytest.fixture(scope="module")
def single(tmp_path_factory):
    """A synthetic scene reconstructed by one process (no launcher): the reference files."""
    scene = tmp_path_factory.mktemp("dist") / "scene"
    generate_scene(scene, SyntheticSceneConfig(seed=2, kind="object", num_views=6, width=224, height=168,
                                               write_known_cameras=True))
    reconstruct(scene, load_config(FAST), log=lambda s: None)
    return scene


def _copy_scene(scene: Path, dst: Path) -> Path:
    shutil.copytree(scene, dst)
    return dst


def _same_depth_files(a: Path, b: Path) -> int:
    """Every file of two depth folders byte-identical (JSON sidecars: all but the timings and the recorded
    outputs' mtimes); returns the count."""
    fa = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file() and not p.name.startswith("."))
    fb = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file() and not p.name.startswith("."))
    assert fa == fb
    for rel in fa:
        if rel.suffix == ".json":
            ja, jb = json.loads((a / rel).read_text()), json.loads((b / rel).read_text())
            ja.pop("timings"), jb.pop("timings")
            for j in (ja, jb):  # the recorded outputs' mtimes differ; their sizes and hashes are compared
                for rec in (j.get("files") or {}).values():
                    if isinstance(rec, dict):
                        rec.pop("mtime_ns", None)
            assert ja == jb, rel
        else:
            assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    return len(fa)


KILL_RANK1 = '''
import os, runpy, signal, sys
import murre.depth.predict as P
real, n = P.write_depth_outputs, [0]
def write(*a, **k):
    if os.environ.get("RANK") == "1" and n[0] == 1:
        os.kill(os.getpid(), signal.SIGKILL)  # rank 1 dies after its first view
    n[0] += 1
    return real(*a, **k)
P.write_depth_outputs = write
sys.argv = [sys.argv[1]] + sys.argv[2:]
runpy.run_path(sys.argv[0], run_name="__main__")
'''


def test_two_processes_resume_a_killed_rank_and_match_one(single, tmp_path):
    scene = _copy_scene(single, tmp_path / "scene")
    shutil.rmtree(scene / "murre" / "depth")
    wrapper = tmp_path / "kill_rank1.py"
    wrapper.write_text(KILL_RANK1)
    p = _launch(wrapper, REPO / "scripts" / "reconstruct.py", scene, *FAST)
    assert p.returncode != 0
    finished = sorted((scene / "murre" / "depth").glob("*.json"))
    assert 1 <= len(finished) < 6, [f.name for f in finished]
    # the rerun (2 processes again) takes over the dead run's lock, computes only the missing views, and
    # every file equals the one-process run's; rank 0 fuses after the barrier
    p = _launch(REPO / "scripts" / "reconstruct.py", scene, *FAST)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    out, todo = p.stdout, 6 - len(finished)
    assert f"{todo} view(s) to compute, {len(finished)} finished" in out
    assert f"[depth] {todo} view(s) split across 2 processes (accelerate)" in out
    assert f"[depth] rank 0/2: {(todo + 1) // 2} view(s)" in out and f"[rank 1] [depth] rank 1/2: {todo // 2} view(s)" in out
    assert out.count("murre reconstruct:") == 1  # one summary: rank 0 fused and reported, rank 1 only depth
    assert _same_depth_files(single / "murre" / "depth", scene / "murre" / "depth") >= 6 * 4
    w = scene / "murre"
    assert (w / "points.ply").stat().st_mtime >= max(f.stat().st_mtime for f in (w / "depth").glob("*.json"))
    assert not (w / ".depth_job.json").exists() and not (w / ".lock").exists()


def _predict_main():
    import importlib.util

    spec = importlib.util.spec_from_file_location("predict_depth_cli", REPO / "scripts" / "predict_depth.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


def test_predict_depth_script_across_processes(single, tmp_path):
    """scripts/predict_depth.py under ``accelerate launch`` (one launch: two processes that each import torch and
    diffusers): the ranks split the views and write files byte-identical to one process.  The scene holds
    every view's depth from another source (seed 0) first: a source fingerprint that differs (issue 17) makes
    every view unfinished for the ranks too, so they split all six instead of skipping depth."""
    from murre.depth.model.tiny import save_tiny_release

    ckpt = save_tiny_release(tmp_path / "tiny", default_denoising_steps=1, default_ensemble_size=2)
    # one view per batch: a view's numbers then do not depend on which views share its UNet batch
    args = [f"model.checkpoint={ckpt}", "model.processing_resolution=32", "model.dtype=fp32", "model.device=cpu",
            "progress=false", "model.views_per_batch=1"]
    one = _copy_scene(single, tmp_path / "one")
    two = _copy_scene(single, tmp_path / "two")
    for s in (one, two):
        shutil.rmtree(s / "murre" / "depth")
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the launched processes (OMP_NUM_THREADS=1): CPU kernels' sums depend on it
    try:
        assert _predict_main()([str(one), *map(str, args), "model.seed=1"]) == 0  # one process, no launcher
        assert _predict_main()([str(two), *map(str, args)]) == 0  # every view finished, from seed 0
    finally:
        torch.set_num_threads(threads)
    p = _launch(REPO / "scripts" / "predict_depth.py", two, *args, "model.seed=1")
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert "[rank 0/2] predicted 3 view(s)" in p.stdout and "[rank 1/2] predicted 3 view(s)" in p.stdout
    assert "6 of 6 view(s) finished across 2 processes" in p.stdout
    _same_depth_files(one / "murre" / "depth", two / "murre" / "depth")


# ------------------------------------------------------------------------------------------ failures
ON_RANK1 = '''
import os, runpy, signal, sys, time
import murre.depth.predict as P
real, n = P.write_depth_outputs, [0]
def write(*a, **k):
    if os.environ.get("RANK") == "1" and n[0] == 1:
        ACTION
    n[0] += 1
    return real(*a, **k)
P.write_depth_outputs = write
sys.argv = [sys.argv[1]] + sys.argv[2:]
runpy.run_path(sys.argv[0], run_name="__main__")
'''


def _ranks(tmp_path: Path, *args, action: str | None = None, timeout: float = 150, wait: tuple = (0, 1)):
    """Two processes of one launch, started as srun would (RANK/WORLD_SIZE/MASTER_* set, nothing that
    stops the others when one exits); ``action`` runs on rank 1 before it writes its second view.  Waits
    for the ranks in ``wait`` (the others are then killed); returns [(exit code, stdout, stderr)] by rank
    (None for a killed rank) and the seconds until the waited ones ended."""
    script = [str(REPO / "scripts" / "reconstruct.py")]
    if action is not None:
        wrapper = tmp_path / "on_rank1.py"
        wrapper.write_text(ON_RANK1.replace("ACTION", action))
        script = [str(wrapper)] + script
    port = _port()
    procs = []
    for r in (0, 1):
        env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
               "CUDA_VISIBLE_DEVICES": "", "OMP_NUM_THREADS": "1", "RANK": str(r), "WORLD_SIZE": "2",
               "LOCAL_RANK": str(r), "LOCAL_WORLD_SIZE": "2", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": port}
        procs.append(subprocess.Popen([sys.executable, *script, *map(str, args)], env=env, text=True,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE))
    t0 = time.monotonic()
    outs: list = [None, None]
    try:
        for r in wait:
            outs[r] = procs[r].communicate(timeout=timeout)
        dt = time.monotonic() - t0
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.communicate()
    return [(p.returncode, *o) if o is not None else None for p, o in zip(procs, outs)], dt


def _errors(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.startswith("error:") or ln.startswith("Traceback")]


def test_rank0_input_error_before_the_first_meeting_point_stops_every_rank(single, tmp_path):
    """Rank 0 fails in SfM's input check (a truncated image) while rank 1 waits for the depth job: both end
    at once (not after the 6 h timeout) with one line each, rank 1 naming process 0 and its message."""
    scene = _copy_scene(single, tmp_path / "scene")
    shutil.rmtree(scene / "murre")
    bad = scene / "images" / "view_003.png"
    bad.write_bytes(bad.read_bytes()[:200])
    (r0, r1), dt = _ranks(tmp_path, scene, *FAST, "depth.barrier_timeout_s=3600")
    assert r0[0] == 2 and r1[0] == 2, (r0, r1)
    e0, e1 = _errors(r0[2]), _errors(r1[2])
    assert len(e0) == 1 and str(bad) in e0[0], r0[2]
    assert e1 == [f"error: process 0 of 2 failed: {e0[0].removeprefix('error: ')}"], r1[2]
    assert dt < 120
    assert not list((scene / "murre").glob("depth/*.json")) and not (scene / "murre" / ".lock").exists()


def test_a_rank_failing_mid_stage_stops_rank_0_before_fusion(single, tmp_path):
    """Rank 1 fails at its second view: rank 0 (its own share written) reports process 1's message in one
    line, exits 2, and fuses nothing; the finished views stay for a resume."""
    scene = _copy_scene(single, tmp_path / "scene")
    w = scene / "murre"
    shutil.rmtree(w / "depth")
    for f in ("points.ply", "mesh.ply"):
        (w / f).unlink(missing_ok=True)
    action = "from murre.scene import SceneError; raise SceneError(a[1] + ': simulated failure on rank 1')"
    (r0, r1), dt = _ranks(tmp_path, scene, *FAST, action=action)
    assert r0[0] == 2 and r1[0] == 2, (r0, r1)
    e0, e1 = _errors(r0[2]), _errors(r1[2])
    assert len(e1) == 1 and e1[0].endswith(": simulated failure on rank 1"), r1[2]
    assert e0 == [f"error: process 1 of 2 failed: {e1[0].removeprefix('error: ')}"], r0[2]
    assert "murre reconstruct:" not in r0[1] and not (w / "points.ply").exists()
    assert len(list((w / "depth").glob("*.json"))) == 3 + 1  # rank 0's share and rank 1's first view
    assert not (w / ".lock").exists()


def test_a_rank_that_stops_answering_ends_the_run_after_the_timeout(single, tmp_path):
    """Rank 1 hangs at its second view: rank 0 waits depth.barrier_timeout_s at the last meeting point,
    then stops with one line saying so (not a 6 h wait, not a hang)."""
    scene = _copy_scene(single, tmp_path / "scene")
    w = scene / "murre"
    shutil.rmtree(w / "depth")
    (w / "points.ply").unlink()
    (r0, _), dt = _ranks(tmp_path, scene, *FAST, "depth.barrier_timeout_s=12", action="time.sleep(600)",
                         timeout=120, wait=(0,))
    assert r0[0] == 2, r0
    e0 = _errors(r0[2])
    assert len(e0) == 1 and "lost the other processes at 'all views written'" in e0[0], r0[2]
    assert e0[0].endswith("did not answer within depth.barrier_timeout_s=12 s"), e0
    assert 12 <= dt < 90 and not (w / "points.ply").exists() and not (w / ".lock").exists()


def test_bench_depth_scaling_fusion_smoke(capsys):
    """scripts/bench_depth_scaling.py's fusion part runs on a few small views (it calls the fusion API the
    stages use: a signature drift breaks it here, not at benchmark time) and prints its table rows."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_depth_scaling", REPO / "scripts" / "bench_depth_scaling.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--skip-depth", "--fusion-views", "4", "--fusion-size", "64x48", "--fusion-voxel", "0.1"]) == 0
    out = capsys.readouterr().out
    for name in ("TSDF (per-pixel uncertainty weights, default)", "TSDF (Open3D native integration)", "point cloud"):
        row = next(ln for ln in out.splitlines() if ln.startswith(f"| fusion, {name} | 4 |"))
        # a time and a rate: point fusion of 4 tiny views can take < 5 ms, printed as 0.00 s
        assert float(row.split("|")[3]) >= 0 and float(row.split("|")[4]) > 0, row
    assert all(int(n) > 100 for n in re.findall(r"TSDF .*: [0-9.]+ s \(([0-9]+) vertices\)", out)), out
    assert len(re.findall(r"vertices\)", out)) == 2 and "CPU: " in out and "load average" in out


MEET_TWICE = '''
import sys, time
import torch.distributed as dist
from murre.depth.distributed import view_group
g = view_group(60, steps=2)
g.exchange("first", g.rank)
if g.rank == 1:
    time.sleep(0.05)
got = g.exchange("last", g.rank)
print("initialized after the last point:", dist.is_initialized(), "payloads:", got, flush=True)
'''


def test_the_group_is_destroyed_after_the_last_meeting_point(tmp_path):
    """After a run's last exchange the process group is torn down while Python is alive.  Left to interpreter
    exit, gloo's teardown made the rank that leaves first abort (SIGABRT, exit 134 instead of 0) in about 1
    of 20 runs of exactly this script; here both ranks must say the group is gone and exit 0."""
    script = tmp_path / "meet_twice.py"
    script.write_text(MEET_TWICE)
    port, procs = _port(), []
    for r in (0, 1):
        env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
               "CUDA_VISIBLE_DEVICES": "", "OMP_NUM_THREADS": "1", "RANK": str(r), "WORLD_SIZE": "2",
               "LOCAL_RANK": str(r), "LOCAL_WORLD_SIZE": "2", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": port}
        procs.append(subprocess.Popen([sys.executable, str(script)], env=env, text=True,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE))
    try:
        outs = [p.communicate(timeout=120) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, out + err[-2000:]
        assert "initialized after the last point: False payloads: [0, 1]" in out, out + err[-2000:]


def test_an_intended_launch_that_runs_one_process_says_so(tmp_path, monkeypatch, capsys):
    """``accelerate launch --num_processes 2`` without ``--multi_gpu`` on a machine without GPUs runs one
    process (accelerate's simple launcher): the run says so in one line.  One real launch (~10 s)."""
    from murre.depth.distributed import single_process_note, view_group

    for k in ("WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT", "SLURM_NTASKS"):
        monkeypatch.delenv(k, raising=False)
    assert single_process_note() is None  # a plain run: nothing to say
    monkeypatch.setenv("MASTER_ADDR", "127.0.0.1")
    monkeypatch.setenv("MASTER_PORT", "29500")
    assert "one process" in single_process_note()
    assert view_group() is None and capsys.readouterr().err.count("note: one process") == 1
    monkeypatch.setenv("WORLD_SIZE", "1")  # torchrun --nproc-per-node 1: one process was asked for
    assert single_process_note() is None
    monkeypatch.delenv("WORLD_SIZE")
    monkeypatch.delenv("MASTER_ADDR")
    monkeypatch.setenv("SLURM_NTASKS", "4")
    assert "SLURM_NTASKS=4" in single_process_note()
    script = tmp_path / "probe.py"
    script.write_text("from murre.depth.distributed import view_group\nprint('group', view_group())\n")
    env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
           "CUDA_VISIBLE_DEVICES": "", "OMP_NUM_THREADS": "1"}
    env.pop("SLURM_NTASKS", None)
    r = subprocess.run([sys.executable, "-m", "accelerate.commands.launch", "--num_processes", "2", "--num_machines",
                        "1", "--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port", _port(),
                        str(script)], capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.count("group None") == 1  # one process, no group
    assert [ln for ln in r.stderr.splitlines() if ln.startswith("note: one process")], r.stderr[-2000:]
