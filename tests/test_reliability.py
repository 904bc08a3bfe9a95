"""Reliability: stale caches, signals, disk full, read-only folders, permissions, resolution caps, the TSDF
grid limit, umask and deterministic runs.

The signal, disk-full and permission cases run the real command line in a subprocess: disk full on a small
tmpfs and read-only folders through a read-only bind mount, both inside a private mount namespace
(``unshare -m``, root only), and unreadable files as user ``nobody`` (root ignores file permissions).
Each skips cleanly where the machine does not allow it.
"""
from __future__ import annotations

import ast
import json
import os
import shlex
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from murre.reconstruct import load_config, reconstruct
from murre.scene.synthetic import SyntheticSceneConfig, generate_scene

REPO = Path(__file__).resolve().parents[1]
FAST = ["fusion=coarse", "evaluation.num_samples=20000", "report.enabled=false", "progress=false"]
ENV = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
       "PYTHONDONTWRITEBYTECODE": "1"}


def _cli(*args, timeout=300, **kw):
    return subprocess.run([sys.executable, str(REPO / "scripts" / "reconstruct.py"), *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, env=ENV, **kw)


def _one_line_error(r, *needles, rc=2):
    err = r.stderr.strip()
    assert r.returncode == rc, (r.returncode, err[-3000:])
    last = err.splitlines()[-1] if err else ""
    assert last.startswith("error:") and "Traceback" not in err and "*** " not in err, err[-3000:]
    for n in needles:
        assert n in last, (n, last)
    return last


# ------------------------------------------------------------------------------------------ sandboxes
def _namespaces_ok() -> bool:
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        return False
    d = tempfile.mkdtemp()
    try:
        r = subprocess.run(["unshare", "-m", "sh", "-c", f"mount -t tmpfs -o size=16k tmpfs {shlex.quote(d)}"],
                           capture_output=True, timeout=30)
        return r.returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False
    finally:
        shutil.rmtree(d, ignore_errors=True)


NAMESPACES = _namespaces_ok()
needs_mounts = pytest.mark.skipif(not NAMESPACES, reason="needs root and mount namespaces (unshare -m) for tmpfs / "
                                                         "read-only bind mounts")


def _ns_run(setup: list[str], argv: list[str], timeout: int = 300):
    """``argv`` in a private mount namespace after the shell commands ``setup`` (mounts vanish with it)."""
    script = " && ".join(setup + ["exec " + " ".join(shlex.quote(str(a)) for a in argv)])
    return subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True, text=True, timeout=timeout,
                          env=ENV)


def _ro_bind(path: Path) -> list[str]:
    q = shlex.quote(str(path))
    return [f"mount --bind {q} {q}", f"mount -o remount,bind,ro {q}"]


AS_NOBODY = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups"]


def _nobody_ok() -> bool:
    """Root can run Python as user nobody, for whom a mode-0 file is unreadable."""
    if os.geteuid() != 0 or shutil.which("setpriv") is None:
        return False
    d = Path(tempfile.mkdtemp())
    try:
        os.chmod(d, 0o755)
        (d / "secret").write_text("x")
        os.chmod(d / "secret", 0)
        code = f"import murre\ntry:\n    open({str(d / 'secret')!r})\nexcept PermissionError:\n    print('denied')"
        r = subprocess.run(AS_NOBODY + [sys.executable, "-c", code], capture_output=True, text=True, env=ENV,
                           cwd="/", timeout=120)
        return r.returncode == 0 and "denied" in r.stdout
    except (OSError, subprocess.SubprocessError):
        return False
    finally:
        shutil.rmtree(d, ignore_errors=True)


needs_nobody = pytest.mark.skipif(not _nobody_ok(), reason="needs root and setpriv to run the command as user nobody")


@pytest.fixture
def world_tmp():
    """A temporary folder every user can enter (pytest's own are 0700)."""
    d = Path(tempfile.mkdtemp(prefix="murre_rel_"))
    os.chmod(d, 0o755)
    yield d
    shutil.rmtree(d, ignore_errors=True)


# ------------------------------------------------------------------------------------------ a finished run
def _scene(root: Path, seed: int = 2, n: int = 6, known: bool = True, **kw) -> Path:
    scene = root / "scene"
    generate_scene(scene, SyntheticSceneConfig(seed=seed, kind="object", num_views=n, width=224, height=168,
                                               write_known_cameras=known, **kw))
    return scene


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A small scene with known cameras, reconstructed once (work folder inside the scene)."""
    root = tmp_path_factory.mktemp("finished")
    scene = _scene(root)
    res = reconstruct(scene, load_config(FAST), log=lambda s: None)
    return scene, res


def _copy_scene(finished, dst: Path) -> Path:
    scene, _ = finished
    shutil.copytree(scene, dst, symlinks=True)  # copy2: mtimes kept, the cache stays valid
    return dst


# ------------------------------------------------------------------------------------------ 1. stale outputs
@pytest.mark.parametrize("damage", ["replaced", "truncated", "emptied"])
def test_cached_stage_whose_output_changed_runs_again(finished, tmp_path, damage):
    """An interrupted run of other fusion options leaves its own mesh.ply; a truncated or zero-byte output
    must not be reported as cached either."""
    import open3d as o3d

    scene = _copy_scene(finished, tmp_path / "scene")
    work = scene / "murre"
    mesh = work / "mesh.ply"
    if damage == "replaced":  # what `fusion=default` interrupted during point fusion leaves behind
        from murre.fusion.tsdf import TsdfOptions
        from murre.reconstruct import FusionOptions, fuse_work_dir

        fuse_work_dir(work, FusionOptions(method="tsdf", tsdf=TsdfOptions(voxel_divisions=64)), log=lambda s: None,
                      progress=False)
        target = mesh
    elif damage == "truncated":
        target = mesh
        target.write_bytes(target.read_bytes()[: target.stat().st_size // 2])
    else:
        target = work / "points.ply"
        target.write_bytes(b"")
    logs = []
    out = reconstruct(scene, load_config(FAST), log=logs.append)
    assert not out.stages["fusion"]["cached"], out.stages["fusion"]
    assert any(str(target) in line and "not the file this stage wrote" in line for line in logs)
    assert out.stages["sfm"]["cached"] and out.stages["depth"]["cached"]
    m = o3d.io.read_triangle_mesh(str(mesh))
    assert len(m.vertices) == out.summary["fusion"]["tsdf"]["vertices"]  # the summary describes the file on disk
    again = reconstruct(scene, load_config(FAST), log=lambda s: None)
    assert all(s["cached"] for s in again.stages.values())


def test_truncated_sparse_points_under_force_depth(finished, tmp_path):
    """force=[depth] with a truncated WORK/sparse/<view>.npz ended in a BadZipFile traceback: SfM's record of
    the file finds it, the sparse stage runs again and the depth is computed from the rewritten points."""
    from murre.depth.sparse import load_view_points

    scene = _copy_scene(finished, tmp_path / "scene")
    sp = sorted((scene / "murre" / "sparse").glob("*.npz"))[1]
    good = load_view_points(sp)
    sp.write_bytes(sp.read_bytes()[: sp.stat().st_size // 2])
    logs = []
    out = reconstruct(scene, load_config(FAST + ["force=[depth]", "fusion.method=tsdf"]), log=logs.append)
    assert any(line.startswith("[sfm] sparse: recomputing: ") and str(sp) in line for line in logs)
    np.testing.assert_array_equal(load_view_points(sp).z, good.z)
    assert out.stages["depth"]["computed"] == 6 and not out.stages["sfm"]["cached"]


# ------------------------------------------------------------------------------------------ 5. TSDF grid limit
def test_open3d_block_limit_and_chunk_sizes():
    from murre.fusion.tsdf import TsdfOptions, max_grid_blocks, open3d_block_limit

    # blocks * r^3 voxels * 16 bytes (4 int32 channels of the marching-cubes scratch) must stay <= 2^31
    assert open3d_block_limit(16) == 32768 and open3d_block_limit(32) == 4096 and open3d_block_limit(8) == 262144
    for r in (4, 8, 16, 32):
        assert max_grid_blocks(r) * r ** 3 * 16 < 2 ** 31
        for gb in (0.5, 4.0, 64.0):
            for weighted in (False, True):
                assert TsdfOptions(block_resolution=r, max_memory_gb=gb, uncertainty_weights=weighted
                                   ).blocks_per_chunk() <= max_grid_blocks(r)
    assert TsdfOptions(max_blocks=10 ** 6).blocks_per_chunk() == max_grid_blocks(16)
    # the default 4 GB used to allow 43,662 blocks of 16^3 per chunk: beyond the limit
    assert TsdfOptions().blocks_per_chunk() < 32768


def test_chunk_plan_margin_included_never_exceeds_the_limit():
    from murre.fusion.tsdf import _keys, plan_chunks

    rng = np.random.default_rng(0)
    # a surface-like block set: a wavy sheet, two blocks thick, plus scattered floaters
    x, y = np.meshgrid(np.arange(60), np.arange(40), indexing="ij")
    z = np.round(6 * np.sin(x / 7.0) + 4 * np.cos(y / 5.0)).astype(int)
    sheet = np.concatenate([np.stack([x, y, z + d], -1).reshape(-1, 3) for d in (0, 1)])
    blocks = np.unique(np.concatenate([sheet, rng.integers(-20, 80, (300, 3))]), axis=0).astype(np.int32)
    for limit in (100, 640, len(blocks) - 1):
        chunks = plan_chunks(blocks, limit)
        assert max(len(allowed) for _, allowed in chunks) <= limit
        cores = np.concatenate([c for c, _ in chunks])
        assert len(cores) == len(blocks) and len(np.unique(_keys(cores))) == len(blocks)  # a partition
        for core, allowed in chunks:  # every grid holds its core
            assert np.isin(_keys(core), allowed).all()
    (core, allowed), = plan_chunks(blocks, len(blocks))
    assert len(core) == len(allowed) == len(blocks)
    cube = np.stack(np.meshgrid(*[np.arange(4)] * 3, indexing="ij"), -1).reshape(-1, 3)  # the smallest chunks
    assert max(len(a) for _, a in plan_chunks(cube, 27)) <= 27


def test_fusion_grids_stay_under_the_limit(monkeypatch):
    """With the limit made small, every Open3D grid fuse_tsdf builds holds at most that many blocks when it
    is meshed, and the chunked mesh is the single-volume mesh."""
    import murre.fusion.tsdf as tsdf
    from murre.fusion import FusionView, TsdfOptions, fuse_tsdf, scene_bounds

    root = Path(tempfile.mkdtemp())
    try:
        syn = generate_scene(root / "s", SyntheticSceneConfig(seed=4, kind="room", num_views=4, width=64, height=48))
        views = [FusionView(v.name, v.width, v.height, v.K, v.cam_from_world, syn.depth_path(v.name),
                            syn.image_path(v.name)) for v in syn.views]
        import open3d as o3d

        V = np.asarray(o3d.io.read_triangle_mesh(str(syn.mesh_path)).vertices)
        bounds = scene_bounds(V, 0.0, 0.0)
        opt = dict(voxel_size=0.08, uncertainty_weights=False, floater_min_weight=0.0)
        single = fuse_tsdf(views, bounds, TsdfOptions(**opt), log=lambda s: None, progress=False)
        n = single.stats["blocks"]
        limit = max(27, n // 4)
        sizes = []
        real_extract = tsdf._Grid.extract

        def spy(self):
            sizes.append(int(self.vbg.hashmap().size()))
            return real_extract(self)

        monkeypatch.setattr(tsdf, "max_grid_blocks", lambda r: limit)
        monkeypatch.setattr(tsdf._Grid, "extract", spy)
        chunked = fuse_tsdf(views, bounds, TsdfOptions(**opt), log=lambda s: None, progress=False)
        assert chunked.stats["chunks"] > 1 and sizes and max(sizes) <= limit, (sizes, limit)
        assert len(chunked.vertices) == len(single.vertices)
        assert np.allclose(chunked.vertices, single.vertices, atol=1e-5)  # canonical order: same arrays
        assert np.array_equal(chunked.triangles, single.triangles)
    finally:
        shutil.rmtree(root, ignore_errors=True)


@pytest.mark.slow
def test_open3d_meshes_a_grid_at_the_limit():
    """The boundary itself, in a subprocess (past it Open3D dies with SIGSEGV): a grid with exactly
    open3d_block_limit(16) active blocks is meshed (about 4.5 GB; chunks are kept at 7/8 of it)."""
    code = """
import numpy as np, open3d as o3d, open3d.core as o3c
from murre.fusion.tsdf import open3d_block_limit
n = open3d_block_limit(16)
vbg = o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32,) * 3,
                                    attr_channels=((1), (1), (3)), voxel_size=0.01, block_resolution=16,
                                    block_count=n, device=o3c.Device("CPU:0"))
side = int(np.ceil(n ** (1 / 3)))
g = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)[:n].astype(np.int32)
vbg.hashmap().activate(o3c.Tensor(g))
assert vbg.hashmap().size() == n
vbg.extract_triangle_mesh(weight_threshold=0.5)
print("meshed", n)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, env=ENV)
    assert r.returncode == 0 and "meshed 32768" in r.stdout, (r.returncode, r.stderr[-2000:])


# ------------------------------------------------------------------------------------------ 6. signals
def _start(args, **kw):
    return subprocess.Popen([sys.executable, str(REPO / "scripts" / "reconstruct.py"), *map(str, args)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**ENV, **kw.pop("env", {})},
                            **kw)


def _wait_for(p, needle: str, timeout: float = 120) -> None:
    t0 = time.time()
    for line in p.stdout:
        if needle in line:
            return
        if time.time() - t0 > timeout:
            break
    p.kill()
    raise AssertionError(f"{needle!r} never logged: {p.stderr.read()[-2000:]}")


def test_sigterm_during_sfm_releases_the_lock(tmp_path):
    """pycolmap's glog handler used to win: a native stack dump, death by signal, the lock left behind."""
    scene = _scene(tmp_path, seed=3, n=6, known=True)
    work = tmp_path / "work"
    p = _start([scene, f"work_dir={work}", *FAST])
    _wait_for(p, "[sfm] matching")
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 143, (p.returncode, err[-3000:])
    assert "SIGTERM received" not in err and "Traceback" not in err, err[-3000:]
    assert err.strip().splitlines()[-1] == ("error: interrupted by SIGTERM (finished stages and views are kept; "
                                            "rerun to resume)")
    assert not (work / ".lock").exists()
    assert not list(work.glob(".tmp_*"))


def test_sigterm_during_a_long_native_call(tmp_path):
    """COLMAP's feature extraction only stops between images: after the grace period the watchdog removes
    the lock and exits (143) with one line, instead of waiting for the extraction to finish."""
    rng = np.random.default_rng(0)
    (tmp_path / "s" / "images").mkdir(parents=True)
    for i in range(4):  # large noise images: seconds of SIFT each, on one thread
        img = cv2.GaussianBlur((rng.random((1600, 2000)) * 255).astype(np.uint8), (5, 5), 1.5)
        cv2.imwrite(str(tmp_path / "s" / "images" / f"{i}.png"), img)
    work = tmp_path / "work"
    p = _start([tmp_path / "s", f"work_dir={work}", "sfm.num_threads=1", "sfm.max_num_features=30000", *FAST],
               env={"MURRE_TERM_GRACE": "1"})
    _wait_for(p, "[sfm] extracting")
    time.sleep(1.0)
    t0 = time.time()
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=120)
    assert time.time() - t0 < 8, "the process waited for the native call"
    assert p.returncode == 143 and "SIGTERM received" not in err, (p.returncode, err[-3000:])
    assert "interrupted by SIGTERM" in err.strip().splitlines()[-1]
    assert not (work / ".lock").exists()


def test_every_entry_point_installs_the_handlers():
    """Each script's ``__main__`` block hands its main to murre.core.cli.run_main, which runs it inside
    murre.core.signals.cli() (the handlers installed after pycolmap's; checked by the next test)."""
    missing = []
    for path in sorted((REPO / "scripts").glob("*.py")):
        tree = ast.parse(path.read_text())
        blocks = [n for n in tree.body if isinstance(n, ast.If) and "__main__" in ast.unparse(n.test)]
        calls = [c for b in blocks for c in ast.walk(b) if isinstance(c, ast.Call)
                 and ast.unparse(c.func) in ("run_main", "cli.run_main", "murre.core.cli.run_main")]
        if not calls:
            missing.append(path.name)
    assert not missing, missing


def test_run_main_installs_the_handlers_and_ends_a_usage_error_in_one_line():
    code = ("from murre.core import signals\nfrom murre.core.cli import run_main\n"
            "from murre.core.errors import ConfigError\n"
            "def main():\n    assert signals.installed(), 'no handlers'\n"
            "    raise ConfigError('x.y must be > 0, got -1')\n"
            "run_main(main)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=ENV)
    assert (r.returncode, r.stderr) == (2, "error: x.y must be > 0, got -1\n"), (r.returncode, r.stderr[-2000:])


def test_signal_handlers_win_over_glog(tmp_path):
    code = ("from murre.core import signals; signals.install(); import pycolmap, open3d, signal, os, time\n"
            "import cv2, numpy as np\n"  # (pycolmap's libz loaded before OpenCV's libpng broke PNG writing)
            f"assert cv2.imwrite({str(tmp_path / 'x.png')!r}, np.zeros((64, 64), np.uint8))\n"
            "assert signals.installed()\n"
            "try:\n    os.kill(os.getpid(), signal.SIGTERM); time.sleep(5)\n"
            "except signals.Terminated as e:\n    print('terminated', e.signum)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=ENV)
    assert r.returncode == 0 and "terminated 15" in r.stdout and "SIGTERM received" not in r.stderr, r.stderr[-2000:]


# ------------------------------------------------------------------------------------------ 8. disk full
@needs_mounts
def test_disk_full_before_sfm(tmp_path):
    """COLMAP aborts the process on a full disk (SQLite "disk is full", a native stack dump): the space is
    checked first."""
    scene = _scene(tmp_path, seed=3, n=6, known=True)
    mnt = tmp_path / "small"
    mnt.mkdir()
    r = _ns_run([f"mount -t tmpfs -o size=256k tmpfs {shlex.quote(str(mnt))}"],
                [sys.executable, REPO / "scripts" / "reconstruct.py", scene, f"work_dir={mnt}/w", *FAST])
    _one_line_error(r, f"{mnt}/w", "not enough free space", "SfM")


@needs_mounts
def test_disk_full_while_fusing(finished, tmp_path):
    scene = _copy_scene(finished, tmp_path / "scene")
    src = scene / "murre"
    for p in ("mesh.ply", "points.ply", "metrics.json", "report.html"):
        (src / p).unlink(missing_ok=True)
    shutil.rmtree(src / "report_files", ignore_errors=True)
    used = sum(-(-p.stat().st_size // 4096) * 4096 for p in src.rglob("*") if p.is_file())
    mnt = tmp_path / "small"
    mnt.mkdir()
    q = shlex.quote
    r = _ns_run([f"mount -t tmpfs -o size={used + 96 * 1024} tmpfs {q(str(mnt))}", f"cp -a {q(str(src))} {q(str(mnt))}/w"],
                [sys.executable, REPO / "scripts" / "reconstruct.py", scene, f"work_dir={mnt}/w", *FAST])
    _one_line_error(r, "No space left on device", f"{mnt}/w/")


@needs_mounts
def test_read_only_folders(finished, tmp_path):
    """A finished run in a read-only scene folder still prints its summary; one that must recompute, or a
    read-only scene without a work folder, stops with one line."""
    scene = _copy_scene(finished, tmp_path / "scene")
    args = [sys.executable, REPO / "scripts" / "reconstruct.py", scene, *FAST]
    r = _ns_run(_ro_bind(scene), args)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "read-only" in r.stdout and "outputs:" in r.stdout and "Traceback" not in r.stderr
    assert "(cached)" in r.stdout.split("time:")[-1]
    r = _ns_run(_ro_bind(scene), args + ["force=[fusion]"])
    _one_line_error(r, str(scene / "murre"), "read-only", "fusion")
    bare = tmp_path / "bare"
    shutil.copytree(scene / "images", bare / "images")
    r = _ns_run(_ro_bind(bare), [sys.executable, REPO / "scripts" / "reconstruct.py", bare, *FAST])
    _one_line_error(r, str(bare / "murre"), "Read-only file system", "work_dir=")


# ------------------------------------------------------------------------------------------ permissions
@needs_nobody
@pytest.mark.parametrize("what", ["file", "folder"])
def test_unreadable_image_or_folder(world_tmp, what):
    """As user nobody: an unreadable image is not "corrupt", and an unreadable sub-folder is not skipped."""
    scene = world_tmp / "s"
    rng = np.random.default_rng(0)
    (scene / "images" / "sub").mkdir(parents=True)
    for i in range(3):
        cv2.imwrite(str(scene / "images" / f"{i}.png"), (rng.random((48, 64, 3)) * 255).astype(np.uint8))
    cv2.imwrite(str(scene / "images" / "sub" / "x.png"), (rng.random((48, 64, 3)) * 255).astype(np.uint8))
    bad = scene / "images" / ("1.png" if what == "file" else "sub")
    for p in [scene, *scene.rglob("*")]:
        os.chmod(p, 0o755 if p.is_dir() else 0o644)
    work = world_tmp / "work"
    work.mkdir()
    os.chmod(work, 0o777)
    os.chmod(bad, 0)
    env = {**ENV, "HOME": str(work), "MPLCONFIGDIR": str(work / "mpl")}
    r = subprocess.run(AS_NOBODY + [sys.executable, str(REPO / "scripts" / "reconstruct.py"), str(scene),
                                    f"work_dir={work}/w", *FAST], capture_output=True, text=True, timeout=300, env=env,
                       cwd=str(world_tmp))
    _one_line_error(r, str(bad), "Permission denied")


# ------------------------------------------------------------------------------------------ 12. caps
def test_resolution_caps_and_voxel_downsampled_points(tmp_path):
    """One view 3x larger than the others: its depth is computed at depth.max_resolution (logged), and
    the fused points are one per TSDF voxel unless points.keep_all."""
    from murre.reconstruct import FusionOptions, fuse_work_dir
    from murre.scene import KnownView, write_known_model

    scene = tmp_path / "scene"
    syn = generate_scene(scene, SyntheticSceneConfig(seed=2, kind="object", num_views=6, width=224, height=168))
    views = []
    for i, v in enumerate(syn.views):
        K, w, h = v.K.copy(), v.width, v.height
        if i == 2:
            w, h = 2 * v.width, 2 * v.height
            img = cv2.imread(str(scene / "images" / v.name))
            cv2.imwrite(str(scene / "images" / v.name), cv2.resize(img, (w, h), interpolation=cv2.INTER_CUBIC))
            K[:2] *= 2  # COLMAP convention: K scales exactly with the image
        views.append(KnownView(v.name, w, h, K, v.cam_from_world))
    write_known_model(scene, views)
    logs = []
    res = reconstruct(scene, load_config(FAST + ["depth.max_resolution=320"]), log=logs.append)
    big = views[2].name
    meta = json.loads((res.work_dir / "depth" / f"{big}.json").read_text())
    assert (meta["width"], meta["height"]) == (320, 240) and np.load(res.work_dir / "depth" / f"{big}.npy").shape == (240, 320)
    small = json.loads((res.work_dir / "depth" / f"{views[0].name}.json").read_text())
    assert (small["width"], small["height"]) == (224, 168)
    assert any("depth.max_resolution=320" in line and big in line and "448x336 -> 320x240" in line for line in logs)
    assert res.metrics["depth"]["views"][big]["abs_rel"] < 0.3  # the downscaled depth still fits its view

    pts = res.summary["fusion"]["points"]
    voxel = res.summary["fusion"]["tsdf"]["voxel_size"]
    assert pts["voxel_size"] == pytest.approx(voxel) and pts["points"] < pts["consistent"]
    from murre.fusion.ply import read_points_ply

    P, _ = read_points_ply(res.work_dir / "points.ply")
    assert len(P) == pts["points"]
    cells = np.floor(P / voxel).astype(np.int64)  # each mean lies in its own voxel
    assert len(np.unique(cells, axis=0)) == len(P)
    from murre.fusion.points import PointFusionOptions

    keep_all = FusionOptions(method="points", points=PointFusionOptions(stride=2, keep_all=True))
    stats = fuse_work_dir(res.work_dir, keep_all, log=lambda s: None, progress=False)
    assert stats["points"]["points"] == stats["points"]["consistent"] > pts["points"]


def test_fusion_reads_large_depth_maps_downscaled(tmp_path):
    """A depth file larger than fusion.max_resolution is read nearest-neighbour downscaled (K follows)."""
    from murre.fusion.views import FusionView

    d = np.arange(400 * 300, dtype=np.float32).reshape(300, 400) + 1
    np.save(tmp_path / "d.npy", d)
    K = np.array([[300.0, 0, 200], [0, 300, 150], [0, 0, 1]])
    v = FusionView("a", 400, 300, K, np.eye(4)[:3], tmp_path / "d.npy", max_resolution=200)
    got = v.load_depth()
    assert got.shape == (150, 200) and v.capped_size() == (200, 150)
    rows, cols = np.arange(150) * 2 + 1, np.arange(200) * 2 + 1  # the pixel whose centre is nearest
    assert np.array_equal(got, d[rows[:, None], cols[None, :]])
    assert np.allclose(v.K_at(200, 150)[:2], K[:2] / 2)
    assert FusionView("a", 400, 300, K, np.eye(4)[:3], tmp_path / "d.npy", max_resolution=0).load_depth().shape == (300, 400)


# ------------------------------------------------------------------------------------------ 13-14.
@pytest.mark.slow
def test_umask_and_deterministic_runs(tmp_path):
    """Two runs from scratch with deterministic=true write byte-identical data files; outputs follow the
    umask (tempfile would make them 0600)."""
    import hashlib

    scene = _scene(tmp_path, seed=3, n=8, known=False, arc_deg=120.0)  # unknown poses: incremental mapping
    args = [scene, "deterministic=true", "report.enabled=false", "evaluation.enabled=false", "fusion=coarse",
            "progress=false"]
    r1 = _cli(*args, f"work_dir={tmp_path / 'a'}", preexec_fn=lambda: os.umask(0o027))
    assert r1.returncode == 0, r1.stderr[-3000:]
    r2 = _cli(*args, f"work_dir={tmp_path / 'b'}")
    assert r2.returncode == 0, r2.stderr[-3000:]

    def digest(work: Path) -> dict:
        return {p.relative_to(work).as_posix(): hashlib.sha1(p.read_bytes()).hexdigest() for p in sorted(work.rglob("*"))
                if p.is_file() and p.suffix in (".npy", ".png", ".ply", ".bin", ".npz")}

    a, b = digest(tmp_path / "a"), digest(tmp_path / "b")
    assert len(a) > 20 and a == b, sorted(k for k in a if a[k] != b.get(k))
    modes = {p.relative_to(tmp_path / "a").as_posix(): stat.S_IMODE(p.stat().st_mode)
             for p in [tmp_path / "a", *(tmp_path / "a").rglob("*")]}
    bad = {k: oct(m) for k, m in modes.items() if m != (0o750 if (tmp_path / "a" / k).is_dir() else 0o640)}
    assert not bad, bad


# ------------------------------------------------------------------------------------------ 11. evaluate / train
def test_evaluate_without_data_root(tmp_path):
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "evaluate.py"), "benchmark=replica",
                        f"hydra.run.dir={tmp_path}"], capture_output=True, text=True, timeout=300, env=ENV,
                       cwd=str(tmp_path))
    _one_line_error(r, "data_root is not set", "data_root=DIR")


def test_train_data_errors(tmp_path):
    """Missing or empty data folders, an empty split file, a split naming a missing scene, and an
    experiment's data overrides on another data config are DataErrors with one line."""
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    from murre.datasets.base import DataError
    from murre.datasets.scene_folder import SceneFolderSource
    from murre.training.config import CONFIG_DIR, register_resolvers

    register_resolvers()
    from hydra import compose, initialize_config_dir

    def dm(*over):
        with initialize_config_dir(str(CONFIG_DIR), version_base="1.3"):
            cfg = compose("train", overrides=["paths.output_dir=" + str(tmp_path / "o"), *over])
        try:
            d = instantiate(cfg.data)
        except InstantiationException as e:  # what a constructor raised (train.py reports the same)
            raise e.__cause__ from None
        d.setup("fit")
        return d

    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match=r"nowhere: folder does not exist"):
        dm("data=scene_folder", f"paths.scenes={tmp_path / 'nowhere'}")
    with pytest.raises(DataError, match=r"empty: no usable frames"):
        dm("data=scene_folder", f"paths.scenes={tmp_path / 'empty'}")
    (tmp_path / "split.txt").write_text("# nothing\n\n")
    with pytest.raises(DataError, match=r"split.txt: split file lists nothing"):
        dm("data=scene_folder", f"paths.scenes={tmp_path / 'empty'}",
           f"data.train.scenes.source.split_file={tmp_path / 'split.txt'}")
    scene = _scene(tmp_path, seed=1, n=2, known=True)
    (tmp_path / "split2.txt").write_text("scene\nno_such_scene\n")
    src = SceneFolderSource(tmp_path, split_file=tmp_path / "split2.txt")
    with pytest.raises(DataError, match=r"1 scene\(s\) of the scenes split do not exist: no_such_scene"):
        src.list_frames()
    SceneFolderSource(tmp_path, split_file=tmp_path / "split2.txt", missing_scenes="skip").list_frames()
    assert scene.is_dir()
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "train.py"), "experiment=debug", "data=hypersim",
                        "logger=none", f"paths.log_dir={tmp_path / 'logs'}"], capture_output=True, text=True,
                       timeout=300, env=ENV, cwd=str(tmp_path))
    _one_line_error(r, "data entry 'synthetic'", "experiment=debug")


# ------------------------------------------------------------------------------------------ the stage engine
def test_stage_records_reuse_and_reasons(tmp_path):
    """murre.core.stages: a stage is reused only with its fingerprint and its outputs as recorded (a folder:
    the files under it); a rewritten shared file is checked against its last writer's record; the reason of
    a recompute is one line; chained stages run after one that ran."""
    from murre.core.stages import StageRecords

    work = tmp_path / "w"
    (work / "dir").mkdir(parents=True)
    a, b, shared = work / "a.txt", work / "dir" / "b.txt", work / "db"
    logs: list[str] = []

    def records(**kw):
        return StageRecords(work / "state.json", work, log=logs.append, **kw)

    r = records(chained=True, prefix="t")
    assert not r.fresh("one", "fp1", [a, shared]) and not r.fresh("two", "fp2", [work / "dir", shared])
    assert logs == []  # a first run says nothing
    a.write_text("a"), b.write_text("b"), shared.write_text("1")
    r.done("one", "fp1", 1.0, outputs=[a, shared])
    shared.write_text("12")  # stage two rewrites the shared file
    r.done("two", "fp2", 2.0, outputs=[work / "dir", shared])
    r = records(chained=True, prefix="t")
    assert r.fresh("one", "fp1", [a, shared]) and r.fresh("two", "fp2", [work / "dir", shared])
    assert set(r.records["two"]["outputs"]) == {"dir/b.txt", "db"}
    b.write_text("B")  # same size, other content
    os.utime(b, ns=(time.time_ns(), time.time_ns() + 10**9))
    r = records(chained=True, prefix="t")
    assert r.fresh("one", "fp1", [a, shared]) and not r.fresh("two", "fp2", [work / "dir", shared])
    assert logs[-1] == f"[t] two: recomputing: {b} is not the file this stage wrote (replaced, truncated or emptied since)"
    r = records(chained=True, prefix="t", force=["one"])
    assert not r.fresh("one", "fp1", [a]) and not r.fresh("two", "fp2", [work / "dir"])
    assert logs[-2:] == ["[t] one: recomputing: forced (force=...)", "[t] two: recomputing: the one stage before it ran"]
    r = records()
    assert not r.fresh("one", "other", [a]) and logs[-1] == "[one] recomputing: options or inputs changed"
    a.unlink()
    assert not records().fresh("one", "fp1", [a]) and logs[-1] == f"[one] recomputing: {a} is missing"
    with pytest.raises(Exception, match=r"read-only but the one stage has to run"):
        records(readonly=True).fresh("one", "fp1", [a])
    doc = json.loads((work / "state.json").read_text())
    assert list(doc["stages"]) == ["one", "two"] and doc["stages"]["one"]["finished"]


def test_stage_records_adopt_an_earlier_versions_record(tmp_path):
    """SfM's records before the engine had no outputs: with legacy_outputs they are reused when the outputs
    exist (as that version checked) and the outputs are recorded from then on."""
    from murre.core.stages import StageRecords

    out = tmp_path / "model"
    out.mkdir()
    (out / "points3D.bin").write_bytes(b"1234")
    (tmp_path / "state.json").write_text(json.dumps({"stages": {"undistortion": {"fingerprint": "f", "seconds": 1.5}},
                                                     "images": {}}))
    r = StageRecords(tmp_path / "state.json", tmp_path, log=print, legacy_outputs=True)
    assert r.fresh("undistortion", "f", [out])
    rec = json.loads((tmp_path / "state.json").read_text())["stages"]["undistortion"]
    assert rec["seconds"] == 1.5 and set(rec["outputs"]) == {"model/points3D.bin"}
    (out / "points3D.bin").write_bytes(b"12")
    assert not StageRecords(tmp_path / "state.json", tmp_path, log=print, legacy_outputs=True).fresh(
        "undistortion", "f", [out])


def test_sqlite_record_ignores_the_header_counters(tmp_path):
    """COLMAP's Database.open runs a write transaction that moves only SQLite's change counters (bytes 27 and
    95 here): the record of the database still matches; a change of its content does not."""
    import pycolmap

    from murre.core.atomic import file_record, record_matches

    db = tmp_path / "database.db"
    cam = pycolmap.Camera(model="PINHOLE", width=64, height=48, params=[100, 100, 32, 24])
    d = pycolmap.Database.open(str(db))
    d.write_camera(cam)
    d.close()
    rec, before = file_record(db), db.read_bytes()
    pycolmap.Database.open(str(db)).close()  # what every later SfM stage and a look with COLMAP's GUI do
    after = db.read_bytes()
    assert rec["sqlite"] and before != after and len(before) == len(after)
    assert [i for i in range(len(after)) if before[i] != after[i]] == [27, 95]
    os.utime(db, ns=(time.time_ns(), time.time_ns() + 10**9))
    assert record_matches(db, rec)
    d = pycolmap.Database.open(str(db))
    d.write_camera(cam)
    d.close()
    assert not record_matches(db, rec)


# ------------------------------------------------------------------------------------------ the work folder's lock
_HOLD = ("import sys, time\nfrom murre.core.lock import work_lock\nwith work_lock(sys.argv[1]):\n"
         "    print('held', flush=True)\n    time.sleep(120)\n")


def test_every_writer_takes_the_lock(finished, tmp_path):
    """fuse.py, predict_depth.py, run_sfm.py force=[sfm] and export.py stop with one line naming the lock and its holder
    while another process holds the work folder, and write nothing.  (Over 20 s on a loaded machine: four
    processes importing torch and pycolmap, side by side.)"""
    from murre.depth.model.tiny import save_tiny_release

    scene = _copy_scene(finished, tmp_path / "scene")
    work = scene / "murre"
    ckpt = save_tiny_release(tmp_path / "ckpt", default_denoising_steps=1, default_ensemble_size=1)
    before = {p: p.stat().st_mtime_ns for p in work.rglob("*")}  # (the holder's .lock comes and stays)
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(work)], stdout=subprocess.PIPE, text=True, env=ENV)
    try:
        assert holder.stdout.readline().strip() == "held"
        s = REPO / "scripts"
        runs = [subprocess.Popen([sys.executable, *map(str, argv)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True, env=ENV)  # (side by side: each spends its seconds importing)
                for argv in ([s / "fuse.py", scene], [s / "run_sfm.py", scene, "force=[sfm]"],
                             [s / "predict_depth.py", scene, f"model.checkpoint={ckpt}", "progress=false"],
                             [s / "export.py", work, "format=depth"])]
        for p in runs:
            out, err = p.communicate(timeout=300)
            _one_line_error(subprocess.CompletedProcess(p.args, p.returncode, out, err),
                            f"{work / '.lock'}: another murre run (pid {holder.pid}")
    finally:
        holder.kill()
        holder.wait()
    assert {p: p.stat().st_mtime_ns for p in work.rglob("*") if p.name != ".lock"} == before
    from murre.core.lock import work_lock

    with work_lock(work):  # the holder was killed: the kernel dropped its flock, the file names a dead pid
        pass
    assert not (work / ".lock").exists()


def test_lock_nests_in_one_process(tmp_path):
    from murre.core.lock import WorkLock, work_lock

    with work_lock(tmp_path) as outer:
        with work_lock(tmp_path):
            assert (tmp_path / ".lock").exists()
        assert (tmp_path / ".lock").exists()  # the inner release keeps the outer's lock
        assert json.loads((tmp_path / ".lock").read_text())["pid"] == os.getpid()
    assert not (tmp_path / ".lock").exists() and isinstance(outer, WorkLock)


# ------------------------------------------------------------------------------------------ disk full during SfM
def _free_kb(mnt: Path, free_kb: int, size: str = "20m") -> list[str]:
    """Mount a tmpfs at ``mnt`` and fill it until ``free_kb`` kB are left."""
    q = shlex.quote(str(mnt))
    return [f"mount -t tmpfs -o size={size} tmpfs {q}",
            f"fallocate -l $(( ($(df -k --output=avail {q} | tail -1) - {free_kb}) * 1024 )) {q}/fill"]


@needs_mounts
def test_disk_full_during_sfm(tmp_path):
    """With 1-2.5 MB free, COLMAP's SQLite used to abort the process (SIGABRT, a native stack dump, the lock
    left: exit 134) or raise a traceback; the estimate said 0.4-0.8 MB.  Now the estimate covers the database
    with its write-ahead log (measured: docs/measurements/sfm_disk.md): one line, exit 2, no lock left; and
    with the space it asks for, SfM runs through.  (~20 s: three processes importing pycolmap, one SfM.)"""
    import re

    scene = _scene(tmp_path, seed=2, n=6, known=True)
    mnt = tmp_path / "small"
    mnt.mkdir()
    q = shlex.quote

    def run(free_kb: int, script: str, *args) -> tuple[subprocess.CompletedProcess, list[str]]:
        cmd = " ".join(q(str(a)) for a in [sys.executable, REPO / "scripts" / script, scene, f"work_dir={mnt}/w", *args])
        r = subprocess.run(["unshare", "-m", "sh", "-c", " && ".join(_free_kb(mnt, free_kb)) +
                            f" && {{ {cmd}; echo \"rc=$?\" >&2; ls -A {q(str(mnt))}/w; }}"],
                           capture_output=True, text=True, timeout=300, env=ENV)
        *err, rc = r.stderr.strip().splitlines()
        return subprocess.CompletedProcess(r.args, int(rc[3:]), r.stdout, "\n".join(err)), r.stdout.split()

    need = None
    for free in (1500, 2500):  # (a traceback, then a SIGABRT before)
        r, left = run(free, "reconstruct.py", *FAST)
        last = _one_line_error(r, f"{mnt}/w", "not enough free space", "SfM")
        need = float(re.search(r"about ([0-9.]+) MB needed", last).group(1))
        assert ".lock" not in left, left
    r, left = run(int(need * 1024) + 100, "run_sfm.py")
    assert r.returncode == 0 and "Traceback" not in r.stderr and "*** " not in r.stderr, r.stderr[-3000:]
    assert {"sfm", "sparse"} <= set(left) and ".lock" not in left


def test_disk_full_inside_a_stage_is_one_line(finished, tmp_path, monkeypatch):
    """Simulated (a tmpfs cannot make COLMAP fail between the space check and its writes reliably): SQLite's
    "database or disk is full" from COLMAP, or an OSError without a file name while the report writes, is one
    line naming the stage's file; the lock is released."""
    from murre.core.errors import OutputError
    from murre.reconstruct import run as run_module
    from murre.sfm import pipeline

    scene = _copy_scene(finished, tmp_path / "scene")
    work = scene / "murre"

    def full(*a, **k):
        raise RuntimeError("[database_sqlite.cc:603] SQLite error: database or disk is full")

    monkeypatch.setattr(pipeline, "extract_features", full)
    with pytest.raises(OutputError, match=rf"^{work / 'sfm' / 'database.db'}: cannot write \(No space left on device\) "
                                          r"in the features stage"):
        reconstruct(scene, load_config(FAST + ["force=[sfm]"]), log=lambda s: None)
    assert not (work / ".lock").exists()

    def no_name(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(run_module, "write_report", no_name)
    scene2 = _copy_scene(finished, tmp_path / "scene2")
    with pytest.raises(OutputError, match=rf"^{scene2 / 'murre' / 'report.html'}: cannot write \(No space left on "
                                          r"device\) in the report stage"):
        reconstruct(scene2, load_config(FAST + ["report.enabled=true"]), log=lambda s: None)
    assert not (scene2 / "murre" / ".lock").exists()


# ------------------------------------------------------------------------------------------ leftovers
def test_disabled_report_is_removed(finished, tmp_path):
    """A run with report.enabled=false removes the report an earlier run wrote (so no page describes an older
    mesh), and only that: a file of the user's beside it stays."""
    scene = _copy_scene(finished, tmp_path / "scene")
    work = scene / "murre"
    reconstruct(scene, load_config(FAST + ["report.enabled=true"]), log=lambda s: None)
    assert (work / "report.html").is_file() and list((work / "report_files").iterdir())
    (work / "notes.html").write_text("mine")
    logs = []
    out = reconstruct(scene, load_config(FAST), log=logs.append)
    assert not (work / "report.html").exists() and not (work / "report_files").exists()
    assert (work / "notes.html").read_text() == "mine" and out.report_path is None
    assert any(line.startswith("[report] off in this run: removed what an earlier run of it wrote (report.html")
               for line in logs)
    assert "report" not in json.loads((work / "run.json").read_text())["stages"]


def test_hydra_chdir_keeps_relative_paths(finished, tmp_path):
    """hydra.job.chdir=true used to resolve a relative scene path in Hydra's output folder ("scene folder does
    not exist")."""
    _copy_scene(finished, tmp_path / "scene")
    r = _cli("scene", "hydra.job.chdir=true", "hydra.run.dir=hydra_out", *FAST, cwd=str(tmp_path))
    assert r.returncode == 0, r.stderr[-3000:]
    assert "(cached)" in r.stdout.split("time:")[-1] and (tmp_path / "hydra_out").is_dir()


# ------------------------------------------------------------------------------------------ 12. ground truth
def test_gt_depth_of_another_shape_is_named(finished, tmp_path):
    """A GT depth map of another shape was resized onto and scored as if it were the view's (a transposed
    map gave AbsRel 0.25 beside 0.11, exit 0).  Now one line names the file and both shapes; every stage
    but the evaluation stays cached (an edited GT file is evaluated again)."""
    scene = _copy_scene(finished, tmp_path / "scene")
    gt = scene / "depth" / "view_001.npy"
    d = np.load(gt)
    np.save(gt, np.ascontiguousarray(d.T))
    r = _cli(scene, *FAST)
    h, w = d.shape
    _one_line_error(r, f"{gt}: ground-truth depth is {w}x{h} (HxW), the depth of view 'view_001.png' is {h}x{w}")
    assert "[evaluation] comparing" in r.stdout and "(cached)" in r.stdout


def test_corrupt_gt_depth_and_mesh_files(finished, tmp_path):
    from murre.core.errors import SceneError
    from murre.evaluation.scene import EvaluationOptions, evaluate_reconstruction

    scene = _copy_scene(finished, tmp_path / "scene")
    opt = EvaluationOptions(num_samples=2000)
    gt = scene / "depth" / "view_002.npy"
    png = gt.with_suffix(".png")  # a 16-bit PNG GT (x gt_depth_scale), cut short
    cv2.imwrite(str(png), (np.load(gt) * 1000).astype(np.uint16))
    gt.unlink()
    png.write_bytes(png.read_bytes()[: png.stat().st_size // 2])
    with pytest.raises(SceneError, match=f"{png}: cannot decode ground-truth depth .*truncated or corrupt"):
        evaluate_reconstruction(scene, scene / "murre", opt, log=lambda s: None)
    png.unlink()
    mesh = scene / "gt_mesh.ply"
    mesh.write_bytes(mesh.read_bytes()[:-100])
    with pytest.raises(SceneError, match=f"{mesh}: ground-truth mesh: truncated"):
        evaluate_reconstruction(scene, scene / "murre", opt, mesh_path=scene / "murre" / "mesh.ply", log=lambda s: None)
