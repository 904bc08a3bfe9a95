"""scripts/reconstruct.py / murre.reconstruct: config mirrors the code, stages cached and resumable, sharded
depth, the Murre source with a tiny checkpoint, the CLIs."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from murre.reconstruct import ConfigError, load_config, options_from_config, reconstruct, shard
from murre.scene.synthetic import SyntheticSceneConfig, generate_scene

REPO = Path(__file__).resolve().parents[1]
FAST = ["fusion=coarse", "evaluation.num_samples=40000", "progress=false"]


def _quiet(*_):
    pass


# ------------------------------------------------------------------------------------------ config
# (the schema walker, the group options and the YAML deltas: tests/test_config_schema.py)


def test_model_group_and_bad_keys():
    cfg = load_config(["scene=/x", "model.checkpoint=/some/where"])
    run = options_from_config(cfg)
    assert run.model.checkpoint == "/some/where"
    from murre.reconstruct import ConfigError

    with pytest.raises(ConfigError, match="fusion.tsdf.voxel_sise"):
        options_from_config(load_config(["scene=/x", "+fusion.tsdf.voxel_sise=1"]))
    with pytest.raises(ConfigError, match="force"):
        options_from_config(load_config(["scene=/x", "force=[meshing]"]))
    with pytest.raises(ConfigError, match="depth.source"):
        options_from_config(load_config(["scene=/x", "depth.source=magic"]))


@pytest.mark.parametrize("override, message", [
    ("fusion.tsdf.voxel_size=abc", "fusion.tsdf.voxel_size must be a number or null, got 'abc'"),
    ("progress=maybe", "progress must be true or false, got 'maybe'"),
    ("depth.min_points=-5", "depth.min_points must be >= 1, got -5"),
    ("depth.min_points=2.5", "depth.min_points must be an integer, got 2.5"),
    ("sfm.max_image_size=0", "sfm.max_image_size must be an integer >= 16, got 0"),
    ("sfm.num_threads=0", "sfm.num_threads must be -1"),
    ("fusion.tsdf.max_memory_gb=-1", "fusion max_memory_gb must be a positive number"),
    ("fusion.points.max_relative_depth=0", "points max_relative_depth must be a positive number"),
    ("evaluation.num_samples=0", "evaluation.num_samples must be >= 1"),
    ("report.jpeg_quality=101", "report.jpeg_quality must be in [1, 100]"),
    ("model.num_inference_steps=ten", "model.num_inference_steps must be an integer or null, got 'ten'"),
    ("model.scheduler=euler", "model.scheduler must be ddim, lcm or null"),
    ("deterministic=yes", "deterministic must be true or false"),
    ("fusion.tsdf=3", "fusion.tsdf must be a mapping"),
])
def test_config_types_and_ranges(override, message):
    """Wrong types are named with their key (they used to be TypeError tracebacks, or passed)."""
    from murre.reconstruct import ConfigError

    with pytest.raises(ConfigError) as e:
        options_from_config(load_config(["scene=/x", override]))
    assert message in str(e.value) and len(str(e.value).splitlines()) == 1
    # ints are accepted where numbers are expected
    assert options_from_config(load_config(["scene=/x", "fusion.tsdf.voxel_size=1"])).fusion.tsdf.voxel_size == 1.0


def test_cli_type_error_is_one_line(tmp_path):
    (tmp_path / "images").mkdir()
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "reconstruct.py"), str(tmp_path),
                        "fusion.tsdf.voxel_size=abc"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert r.stderr.strip() == "error: fusion.tsdf.voxel_size must be a number or null, got 'abc'"


def test_shard_is_a_partition():
    items = [f"v{i}" for i in range(11)]
    parts = [shard(items, r, 3) for r in range(3)]
    assert sorted(sum(parts, [])) == sorted(items)
    assert max(map(len, parts)) - min(map(len, parts)) <= 1


# ------------------------------------------------------------------------------------------ runs
@pytest.fixture(scope="module")
def done(tmp_path_factory):
    """A synthetic object scene with known cameras, reconstructed once with the baseline."""
    root = tmp_path_factory.mktemp("recon")
    scene = root / "scene"
    generate_scene(scene, SyntheticSceneConfig(seed=2, kind="object", num_views=6, width=224, height=168,
                                               write_known_cameras=True))
    logs = []
    res = reconstruct(scene, load_config(FAST), log=logs.append)
    return scene, res, logs


def _copy_work(done, dst: Path) -> Path:
    scene, res, _ = done
    shutil.copytree(res.work_dir, dst)
    return dst


def test_end_to_end_outputs_metrics_and_loud_baseline(done):
    scene, res, logs = done
    w = res.work_dir
    for f in ("mesh.ply", "points.ply", "report.html", "metrics.json", "run.json", "reconstruct.log"):
        assert (w / f).is_file(), f
    assert res.is_baseline and any("BASELINE" in line for line in logs)
    assert "BASELINE" in (w / "report.html").read_text()
    m = res.metrics
    assert m["alignment"]["source"].startswith("identity")
    assert 0 < m["depth"]["mean"]["abs_rel"] < 0.3 and m["depth"]["mean"]["delta1"] > 0.6
    (thr, mm), = m["mesh"].items()
    assert mm["fscore"] > 0.05 and mm["precision"] > 0.3  # 6 views, coarse voxels: plumbing, not quality
    assert set(m["points"]) == set(m["mesh"])
    state = json.loads((w / "run.json").read_text())
    assert set(state["stages"]) == {"sfm", "depth", "fusion", "evaluation", "report"}
    assert not list(w.glob(".tmp_*")) and not (w / ".lock").exists()
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(w / "mesh.ply"))
    assert mesh.has_vertex_colors() and len(mesh.triangles) > 1000


def test_second_run_is_cached(done, tmp_path):
    scene, res, _ = done
    work = _copy_work(done, tmp_path / "w")
    again = reconstruct(scene, load_config(FAST + [f"work_dir={work}"]), log=_quiet)
    assert all(s.get("cached") for s in again.stages.values()), again.stages
    assert again.stages["depth"]["computed"] == 0
    # a fusion option change re-runs fusion (and what follows), not SfM or depth
    third = reconstruct(scene, load_config(FAST + [f"work_dir={work}", "fusion.tsdf.trunc_voxels=3"]), log=_quiet)
    assert third.stages["sfm"]["cached"] and third.stages["depth"]["cached"]
    assert not third.stages["fusion"]["cached"] and not third.stages["evaluation"]["cached"]


def test_interrupted_depth_stage_resumes(done, tmp_path, monkeypatch):
    import murre.depth.predict as predict

    scene, res, _ = done
    work = _copy_work(done, tmp_path / "w")
    real, calls = predict.write_depth_outputs, []

    def dying(*a, **k):
        if len(calls) == 2:
            raise KeyboardInterrupt
        calls.append(a[1])
        return real(*a, **k)

    monkeypatch.setattr(predict, "write_depth_outputs", dying)
    with pytest.raises(KeyboardInterrupt):
        reconstruct(scene, load_config(FAST + [f"work_dir={work}", "conditioning.knn_k=2"]), log=_quiet)
    assert not (work / ".lock").exists()
    (work / "depth" / ".tmp_leftover.npy").write_bytes(b"half")  # as if killed mid-write
    monkeypatch.setattr(predict, "write_depth_outputs", real)
    logs = []
    out = reconstruct(scene, load_config(FAST + [f"work_dir={work}", "conditioning.knn_k=2"]), log=logs.append)
    assert out.stages["depth"]["computed"] == 6 - 2
    assert not (work / "depth" / ".tmp_leftover.npy").exists()
    assert any("interrupted run" in line for line in logs)


@pytest.mark.multiprocess  # depth.num_processes=2 spawns the workers
def test_sharded_depth_matches_single_process(done, tmp_path):
    scene, res, _ = done
    work = _copy_work(done, tmp_path / "w")
    out = reconstruct(scene, load_config(FAST + [f"work_dir={work}", "force=[depth]", "depth.num_processes=2",
                                                 "report.enabled=false"]), log=_quiet)
    assert out.stages["depth"]["computed"] == 6
    for p in sorted((res.work_dir / "depth").glob("*.png.npy")):
        a, b = np.load(p), np.load(work / "depth" / p.name)
        assert np.array_equal(a, b), p.name


def test_murre_source_with_tiny_checkpoint(done, tmp_path, monkeypatch):
    import murre.depth.stage as stage
    from murre.depth.model.tiny import save_tiny_release

    scene, res, _ = done
    real, loops = stage.predict_scene, []

    def spy(pipe, *a, **k):  # the stage's views go through the one per-view loop
        loops.append(type(pipe).__name__)
        return real(pipe, *a, **k)

    monkeypatch.setattr(stage, "predict_scene", spy)
    ckpt = save_tiny_release(tmp_path / "tiny", default_denoising_steps=1, default_ensemble_size=2)
    work = _copy_work(done, tmp_path / "w")
    logs = []
    out = reconstruct(scene, load_config(FAST + [f"work_dir={work}", f"model.checkpoint={ckpt}",
                                                 "model.processing_resolution=32", "model.dtype=fp32",
                                                 "fusion.tsdf.uncertainty_weights=true", "report.enabled=false"]),
                      log=logs.append)
    assert out.depth_source == "murre" and not any("WARNING: BASELINE" in line for line in logs)
    assert loops == ["MurrePipeline"]
    assert out.stages["depth"]["computed"] == 6
    meta = json.loads(next((work / "depth").glob("*.png.json")).read_text())
    assert meta["settings"]["source"] == "murre" and meta["has_uncertainty"]
    assert out.mesh_path is not None


@pytest.mark.parametrize("case", ["missing", "empty", "no_unet", "truncated_weights"])
def test_checkpoint_is_checked_before_any_stage(done, tmp_path, case):
    """A bad model.checkpoint used to surface after SfM (minutes on real scenes)."""
    from murre.depth.model.tiny import save_tiny_release
    from murre.scene import SceneError

    scene, res, _ = done
    ckpt = tmp_path / "ckpt"
    if case == "empty":
        ckpt.mkdir()
    elif case != "missing":
        save_tiny_release(ckpt)
        if case == "no_unet":
            shutil.rmtree(ckpt / "unet")
        else:
            w = next((ckpt / "unet").glob("*.safetensors"))
            w.write_bytes(w.read_bytes()[: w.stat().st_size - 1000])
    work = tmp_path / "w"
    t0 = __import__("time").perf_counter()
    with pytest.raises(SceneError) as e:
        reconstruct(scene, load_config(FAST + [f"work_dir={work}", f"model.checkpoint={ckpt}"]), log=_quiet)
    assert str(ckpt) in str(e.value) and len(str(e.value).splitlines()) == 1
    want = {"missing": "does not exist", "empty": "is empty", "no_unet": "unet", "truncated_weights": "truncated"}[case]
    assert want in str(e.value)
    assert not (work / "sfm").exists()  # no stage ran
    assert __import__("time").perf_counter() - t0 < 30


def _load_script(name: str):
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"_script_{name}", REPO / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _nan_weights(ckpt: Path) -> None:
    """Corrupt the UNet weights as a bad copy would: the second half of the data bytes, header intact."""
    w = next((ckpt / "unet").glob("*.safetensors"))
    b = bytearray(w.read_bytes())
    start = 8 + int.from_bytes(b[:8], "little")
    half = start + (len(b) - start) // 2
    b[half:] = b"\xff" * (len(b) - half)
    w.write_bytes(bytes(b))


def test_predict_depth_source_and_nonfinite_weights(done, tmp_path, capsys):
    """predict_depth.py: a second run with other settings or another checkpoint recomputes (it used to say
    "skipped N finished"); NaN weights stop the run naming the checkpoint, and the good depth stays."""
    from murre.depth.model.tiny import save_tiny_release

    scene, res, _ = done
    work = _copy_work(done, tmp_path / "w")
    a = save_tiny_release(tmp_path / "a", default_denoising_steps=1, default_ensemble_size=1)
    b = save_tiny_release(tmp_path / "b", seed=1, default_denoising_steps=1, default_ensemble_size=1)
    from murre.core.cli import run

    pd = _load_script("predict_depth")
    base = [str(scene), f"work_dir={work}", "--image-dir", str(scene / "images"), "model.processing_resolution=32",
            "model.dtype=fp32", "progress=false"]

    def go(*args):
        rc = run(pd.main, base + list(args))
        return rc, capsys.readouterr()

    rc, out = go(f"model.checkpoint={a}")
    assert rc == 0 and "predicted 6 view(s), skipped 0" in out.out
    rc, out = go(f"model.checkpoint={a}")
    assert "predicted 0 view(s), skipped 6" in out.out
    rc, out = go(f"model.checkpoint={a}", "model.ensemble_size=2", "model.num_inference_steps=2")
    assert "predicted 6 view(s), skipped 0" in out.out  # other settings: recomputed
    rc, out = go(f"model.checkpoint={b}", "model.ensemble_size=2", "model.num_inference_steps=2")
    assert "predicted 6 view(s), skipped 0" in out.out  # another checkpoint: recomputed
    good = {p.name: p.read_bytes() for p in (work / "depth").iterdir()}
    _nan_weights(b)
    for extra in ((), ("force=[depth]",)):
        rc, out = go(f"model.checkpoint={b}", "model.ensemble_size=2", "model.num_inference_steps=2", *extra)
        last = out.err.strip().splitlines()[-1]  # (after the loaders' progress bars)
        assert rc == 2 and last.startswith(f"error: {b}: the model predicted non-finite values"), out.err
        assert "Traceback" not in out.err
        assert {p.name: p.read_bytes() for p in (work / "depth").iterdir()} == good  # nothing replaced


def test_nonfinite_weights_in_reconstruct(done, tmp_path):
    from murre.depth.model.tiny import save_tiny_release
    from murre.depth.predict import NonFiniteDepthError

    scene, res, _ = done
    ckpt = save_tiny_release(tmp_path / "bad", default_denoising_steps=1, default_ensemble_size=1)
    _nan_weights(ckpt)
    work = _copy_work(done, tmp_path / "w")
    before = {p.name: p.read_bytes() for p in (work / "depth").iterdir()}
    with pytest.raises(NonFiniteDepthError, match=str(ckpt)):
        reconstruct(scene, load_config(FAST + [f"work_dir={work}", f"model.checkpoint={ckpt}", "model.dtype=fp32",
                                               "model.processing_resolution=32"]), log=_quiet)
    assert {p.name: p.read_bytes() for p in (work / "depth").iterdir()} == before
    assert not (work / ".lock").exists()


def test_workers_die_with_their_parent(done, tmp_path):
    """kill -9 of reconstruct.py with depth.num_processes=2 used to leave both workers running."""
    import os
    import signal
    import time

    from murre.depth.model.tiny import save_tiny_release

    scene, res, _ = done
    ckpt = save_tiny_release(tmp_path / "tiny", default_denoising_steps=1, default_ensemble_size=1)
    work = _copy_work(done, tmp_path / "w")
    p = subprocess.Popen([sys.executable, str(REPO / "scripts" / "reconstruct.py"), str(scene), f"work_dir={work}",
                          f"model.checkpoint={ckpt}", "model.dtype=fp32", "model.processing_resolution=32",
                          "depth.num_processes=2", *FAST], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)

    def stat(pid):
        try:
            rest = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            return rest[0], int(rest[1])  # state, ppid
        except (OSError, IndexError):
            return None, None

    def workers_of(ppid):
        out = []
        for d in Path("/proc").iterdir():
            if d.name.isdigit() and stat(d.name)[1] == ppid:
                try:
                    if b"spawn_main" in (d / "cmdline").read_bytes():
                        out.append(int(d.name))
                except OSError:
                    pass
        return out

    def alive(pid):  # an orphan that exited may linger as a zombie until init reaps it
        state, _ = stat(pid)
        return state is not None and state not in ("Z", "X")

    def loaded_torch(pid):  # torch is first imported by the depth work itself, after the worker's set-up
        try:
            return "libtorch_cpu" in Path(f"/proc/{pid}/maps").read_text()
        except OSError:
            return False

    try:
        t0 = time.time()
        workers = []
        while len(workers) < 2 or not all(loaded_torch(w) for w in workers):
            assert p.poll() is None, p.stderr.read()[-2000:]
            assert time.time() - t0 < 240, "the workers never started"
            time.sleep(0.1)
            workers = workers_of(p.pid)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=30)
        deadline = time.time() + 3
        while time.time() < deadline and any(alive(w) for w in workers):
            time.sleep(0.1)
        left = [w for w in workers if alive(w)]
        for w in left:
            os.kill(w, signal.SIGKILL)
        assert not left, "workers outlived their parent"
    finally:
        if p.poll() is None:
            p.kill()


def test_cli_and_fuse_script(done, tmp_path):
    scene, res, _ = done
    work = _copy_work(done, tmp_path / "w w")  # a path with a space
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "reconstruct.py"), str(scene), f"work_dir={work}",
                        *FAST], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "DEPTH SOURCE: BASELINE" in r.stdout and "outputs:" in r.stdout
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "fuse.py"), str(scene), f"work_dir={work}",
                        "fusion.method=tsdf", "fusion.tsdf.voxel_divisions=64", "progress=false"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "mesh.ply" in r.stdout


def _fuse_script():
    import importlib.util

    spec = importlib.util.spec_from_file_location("murre_fuse_script", REPO / "scripts" / "fuse.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_fuse_script_defaults_are_reconstructs():
    """scripts/fuse.py without options fuses with exactly the fusion options of reconstruct's default
    config (the bug: its --uncertainty-weights was store_true over a default of True, so it fused without
    the per-pixel weights that reconstruct uses); its overrides are reconstruct's keys."""
    fuse = _fuse_script()
    scene, work, fusion, progress = fuse.parse(["/nowhere"])
    assert fusion == options_from_config(load_config(["scene=/nowhere"])).fusion
    assert fusion.tsdf.uncertainty_weights is True and work == Path("/nowhere/murre") and progress
    _, work, fusion, progress = fuse.parse(["/x", "fusion=coarse", "fusion.tsdf.uncertainty_weights=false",
                                            "work_dir=/w", "progress=false"])
    want = options_from_config(load_config(["scene=/x", "fusion=coarse", "fusion.tsdf.uncertainty_weights=false"]))
    assert fusion == want.fusion and not fusion.tsdf.uncertainty_weights and work == Path("/w") and not progress
    with pytest.raises(ConfigError, match="fusion.method"):
        fuse.parse(["/x", "fusion.method=voxels"])
    with pytest.raises(ConfigError):
        fuse.parse(["/x", "fusion.no_such_knob=1"])


def test_fuse_script_gives_reconstructs_mesh(done, tmp_path):
    """The same depth, the same overrides: scripts/fuse.py rewrites the mesh reconstruct's fusion stage
    wrote, to the vertex."""
    import open3d as o3d

    scene, res, _ = done
    scene = Path(shutil.copytree(scene, tmp_path / "scene"))  # (the work folder refers to the scene's images)
    work = scene / res.work_dir.relative_to(done[0])
    before = np.asarray(o3d.io.read_triangle_mesh(str(work / "mesh.ply")).vertices)
    (work / "mesh.ply").unlink()
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "fuse.py"), str(scene), f"work_dir={work}",
                        *[a for a in FAST if a.startswith(("fusion", "progress"))], "fusion.method=tsdf"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    after = np.asarray(o3d.io.read_triangle_mesh(str(work / "mesh.ply")).vertices)
    assert len(before) > 100 and before.shape == after.shape and np.allclose(before, after, atol=1e-6)


def test_bench_fusion_reads_a_work_folder_as_the_stage_does(done, tmp_path, capsys):
    """scripts/bench_fusion.py --work-dir: the point fusions of a reconstruction's work folder, each a table row,
    then the output-resolution cloud against the full one; its output-resolution cloud is the one the fusion
    stage writes at the default options (the same views, neighbours and voxel)."""
    import importlib.util

    from murre.fusion import FusionOptions, fuse_work_dir, read_points_ply

    scene, res, _ = done
    scene = Path(shutil.copytree(scene, tmp_path / "scene"))  # (the work folder refers to the scene's images)
    work = scene / res.work_dir.relative_to(done[0])
    spec = importlib.util.spec_from_file_location("bench_fusion", REPO / "scripts" / "bench_fusion.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--work-dir", str(work), "--methods", "points", "points_full"]) == 0
    out = capsys.readouterr().out
    fast = next(ln for ln in out.splitlines() if ln.startswith("| points (output resolution) |"))
    assert next(ln for ln in out.splitlines() if ln.startswith("| points keep_all (every pixel) |"))
    stats = fuse_work_dir(work, FusionOptions(method="points"), log=_quiet, progress=False)
    n = len(read_points_ply(work / "points.ply")[0])
    assert n == stats["points"]["points"] > 100 and fast.rstrip(" |").endswith(f"| {n} points"), (fast, n)
    assert "output resolution vs full resolution merged per voxel" in out and "CPU: " in out


def test_cli_bad_override_and_missing_scene(tmp_path):
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "reconstruct.py"), str(tmp_path / "nope"),
                        "progress=false"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.strip().startswith("error:") and "nope" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    (tmp_path / "images").mkdir()
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "reconstruct.py"), str(tmp_path),
                        "fusion.method=voxels"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "fusion.method" in r.stderr and "Traceback" not in r.stderr


def test_baseline_depth_unit():
    from murre.depth.baseline import BaselineOptions, baseline_depth, knn_spread
    from murre.depth.sparse import ViewPoints

    rng = np.random.default_rng(0)
    u, v = rng.uniform(0, 64, 40), rng.uniform(0, 48, 40)
    z = np.where(u < 32, 2.0, 4.0)  # a depth step at u = 32
    vp = ViewPoints("a.png", 64, 48, u, v, z, np.zeros(40), np.full(40, 3))
    out = baseline_depth(vp, 64, 48, BaselineOptions())
    d, valid = vp.rasterize()
    assert np.allclose(out.depth[valid], d[valid], rtol=1e-5)  # the SfM depth where there are points
    assert out.depth.min() >= 2.0 - 1e-5 and out.depth.max() <= 4.0 + 1e-5
    assert out.uncertainty[:, 30:34].mean() > 5 * out.uncertainty[:, :10].mean()  # large across the step
    assert np.array_equal(knn_spread(d, valid), out.uncertainty)
    few = baseline_depth(vp.subset(np.arange(40) < 5), 64, 48, BaselineOptions(min_points=10))
    assert not few.depth.any() and "min_points" in few.note
    sparse_only = baseline_depth(vp, 64, 48, BaselineOptions(), {"knn_k": 0})
    assert np.array_equal(sparse_only.depth > 0, valid) and sparse_only.uncertainty is None
