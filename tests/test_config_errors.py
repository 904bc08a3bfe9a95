"""Bad options are one line naming the key, before anything runs (issue 25's config items): paths from the command
line are data, never interpolated; what cannot fit in memory is refused with an estimate; out-of-range
conditioning, voxel, camera model and step counts; the training run's typos, checkpoints and batch sizes."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from murre.core.cli import quote_override as hydra_quote
from murre.core.errors import CheckpointError, ConfigError
from murre.core.memory import available_bytes, check_fits
from murre.core.schema import verbatim, verbatim_overrides
from murre.reconstruct import command_line_overrides, load_config, options_from_argv, options_from_config

REPO = Path(__file__).resolve().parents[1]
NASTY = ["sc${oc.env:NO_SUCH_VAR,}", "a b,c=d", "it's", "a\\b", "a\\${x}", "a\\\\${x}", "${x}", "\\", "end\\",
         "x'y\\'z", "a$b", "a${", "[1,2]", "null", "1e9", "~/x", "${a}${b}\\${c}", '"dq"', "a=b", "${}"]


def _script(name: str, *args: str, cwd: Path | None = None, timeout: int = 180, env: dict | None = None):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1", **(env or {})}
    env.pop("MURRE_CHECKPOINT", None)
    return subprocess.run([sys.executable, str(REPO / "scripts" / name), *args], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=cwd)


def _one_line_error(r, *words: str) -> str:
    err = r.stderr.strip()
    assert r.returncode == 2, (r.returncode, r.stderr[-3000:])
    assert "Traceback" not in r.stderr and len(err.splitlines()) == 1 and err.startswith("error: "), err[-3000:]
    for w in words:
        assert w in err, (w, err)
    return err


# ------------------------------------------------------------------------------------------ paths are data
@pytest.mark.parametrize("value", NASTY)
def test_a_path_composes_verbatim(value):
    """verbatim(): the override composes to exactly the string (OmegaConf interpolation and Hydra quoting escaped);
    a value the user quoted for Hydra first (hydra_quote) too, and one typed as it is (a value in matching quotes
    is taken as quoted for Hydra)."""
    assert load_config([f"scene={verbatim(value)}"]).scene == value
    assert load_config(command_line_overrides([f"scene={hydra_quote(value)}"])).scene == value
    typed = load_config(command_line_overrides([f"work_dir={value}", "scene=/x"])).work_dir
    assert typed == (value[1:-1] if value[0] == value[-1] and value[0] in "'\"" else None if value == "null"
                     else value)  # key=null: no path


def test_command_line_paths_of_every_script_are_verbatim(tmp_path):
    from murre.benchmarks.config import PATH_KEYS as EVAL_KEYS
    from murre.training.config import PATH_KEYS as TRAIN_KEYS
    from tests.helpers.training import compose

    p = "/data/run${oc.env:NO_SUCH_VAR,}"
    cfg = compose(verbatim_overrides([f"ckpt_path={p}", f"paths.data_dir={p}", "paths.output_dir=/o"], TRAIN_KEYS))
    assert (cfg.ckpt_path, cfg.paths.data_dir) == (p, p)
    assert verbatim_overrides(["seed=${oc.env:X,1}", "-m", "fusion=coarse"], TRAIN_KEYS) == \
        ["seed=${oc.env:X,1}", "-m", "fusion=coarse"]  # other values keep Hydra's interpolation
    ev = verbatim_overrides([f"data_root={p}", f"gt_root={p}"], EVAL_KEYS)
    assert ev == [f"data_root={verbatim(p)}", f"gt_root={verbatim(p)}"]
    scene, opts = options_from_argv([str(tmp_path / "sc${oc.env:NO_SUCH_VAR,}"), f"work_dir={p}"], "usage")
    assert (opts.scene, opts.work_dir) == (str(tmp_path / "sc${oc.env:NO_SUCH_VAR,}"), p)


def test_a_scene_path_with_an_interpolation_is_that_folder(tmp_path):
    """BAD 5: scripts/reconstruct.py 'sc${oc.env:NO_SUCH_VAR,}' used to reconstruct the folder 'sc' (exit 0):
    the path is now that folder, which does not exist here (exit 2, naming it); 'sc' is left alone."""
    (tmp_path / "sc" / "images").mkdir(parents=True)
    r = _script("reconstruct.py", str(tmp_path / "sc${oc.env:NO_SUCH_VAR,}"), "progress=false")
    _one_line_error(r, "sc${oc.env:NO_SUCH_VAR,}", "does not exist")
    assert not (tmp_path / "sc" / "murre").exists()


# ------------------------------------------------------------------------------------------ memory
def test_the_memory_reader_and_check():
    avail = available_bytes()
    assert 0 < avail < 1 << 50
    check_fits(1000, "x.y", "a thing", available=2000)
    with pytest.raises(ConfigError, match=r"^x\.y=9: a thing needs about 3\.0 kB of memory, only 2\.0 kB available$"):
        check_fits(3000, "x.y=9", "a thing", available=2000)


def test_evaluation_samples_that_cannot_fit_are_refused(tmp_path):
    """BAD 8: evaluation.num_samples=2000000000 was accepted and the OOM killer ended the run (107 s, 24 GB)."""
    from murre.reconstruct.config import EVALUATION_BYTES_PER_SAMPLE

    n = 2_000_000_000
    assert n * EVALUATION_BYTES_PER_SAMPLE > available_bytes()  # (this machine: the test's premise)
    with pytest.raises(ConfigError, match=r"^evaluation\.num_samples=2000000000: .* needs about [\d.]+ [GT]B"):
        options_from_config(load_config(["scene=/x", f"evaluation.num_samples={n}"]))
    options_from_config(load_config(["scene=/x", f"evaluation.num_samples={n}", "evaluation.enabled=false"]))
    (tmp_path / "images").mkdir()
    _one_line_error(_script("reconstruct.py", str(tmp_path), f"evaluation.num_samples={n}"), "evaluation.num_samples")


def test_the_ensemble_memory_estimate():
    """MurrePipeline.memory_estimate, from the formula: every member's decoded depth (float32) and its noise and
    final latents at the padded processing size, the median's copies of one view's members, one decode call."""
    from murre.depth.model.tiny import build_tiny_pipeline

    pipe = build_tiny_pipeline()
    m, f, L = pipe.pad_multiple, pipe.latent_factor, pipe.layout.latent_channels
    ch = max(pipe.vae.config.block_out_channels)
    hp, wp = -(-48 // m) * m, -(-64 // m) * m
    E = 3
    est = pipe.memory_estimate([(64, 48), (64, 48)], ensemble_size=E, batch_size=2, processing_resolution=0)
    assert est["members"] == 2 * E * (hp * wp + 2 * L * (hp // f) * (wp // f)) * 4 + 3 * E * hp * wp * 4
    assert est["batch"] == 2 * hp * wp * ch * 4 * 2


def test_an_ensemble_that_cannot_fit_is_refused_before_allocating():
    """BAD 8: model.ensemble_size=100000 grew to 15 GB in 94 s before the OOM killer; now refused in one line
    with the estimate, before predict_views allocates (the battery's 4 views of 128x96)."""
    from murre.depth.model.tiny import build_tiny_pipeline
    from murre.depth.predict import _check_memory

    pipe = build_tiny_pipeline()
    with pytest.raises(ConfigError, match=r"^model\.ensemble_size=100000: .* needs about [\d.]+ [GT]B of memory"):
        _check_memory(pipe, [(128, 96)] * 4, {"ensemble_size": 100000, "batch_size": 1})
    with pytest.raises(ConfigError, match=r"model\.batch_size"):  # one decode call of them all
        _check_memory(pipe, [(128, 96)], {"ensemble_size": 20000, "processing_resolution": 0})
    _check_memory(pipe, [(128, 96)] * 4, {"ensemble_size": 5})


# ------------------------------------------------------------------------------------------ ranges
@pytest.mark.parametrize("override, message", [
    ("conditioning.knn_k=1000000000", "conditioning.knn_k must be an integer in [0, 256]"),
    ("conditioning.knn_k=-1", "conditioning.knn_k must be an integer in [0, 256]"),
    ("sfm.camera_model=FOO", "sfm.camera_model must be a COLMAP camera model"),
    ("model.ensemble_size=0", "model.ensemble_size must be an integer >= 1"),
    ("conditioning.max_depth=-1", "conditioning.max_depth must be a positive number"),
])
def test_out_of_range_options_are_one_line(override, message):
    with pytest.raises(ConfigError) as e:
        options_from_config(load_config(["scene=/x", override]))
    assert message in str(e.value) and len(str(e.value).splitlines()) == 1


def test_camera_models_are_colmaps():
    pycolmap = pytest.importorskip("pycolmap")
    from murre.sfm.pipeline import CAMERA_MODELS

    assert set(CAMERA_MODELS) == {m for m in pycolmap.CameraModelId.__members__ if m != "INVALID"}


def test_the_cli_refuses_bad_options_in_one_line(tmp_path):
    """WEAK config: each of these was accepted (an empty mesh) or a traceback."""
    (tmp_path / "images").mkdir()
    for override, key in [("conditioning.knn_k=1000000000", "conditioning.knn_k"),
                          ("sfm.camera_model=FOO", "sfm.camera_model")]:
        _one_line_error(_script("reconstruct.py", str(tmp_path), override), key)


def test_a_voxel_too_small_for_the_scene_is_one_line():
    """WEAK config: fusion.tsdf.voxel_size=1e-30 was an Open3D RuntimeError traceback at marching cubes."""
    from murre.fusion.tsdf import TsdfOptions, resolve_geometry
    from murre.fusion.views import Bounds

    bounds = Bounds(np.zeros(3), np.ones(3))
    with pytest.raises(ConfigError, match=r"^fusion\.tsdf\.voxel_size=1e-30: .* too small for this scene"):
        resolve_geometry([], bounds, TsdfOptions(voxel_size=1e-30))
    assert resolve_geometry([], bounds, TsdfOptions(voxel_size=1e-3)).voxel_size == 1e-3


def test_knn_k_0_says_densification_is_off(tmp_path):
    """conditioning.knn_k=0 is the paper's k = 0 ablation: accepted, and the log says the densification is off."""
    from murre.reconstruct import reconstruct
    from murre.scene.synthetic import SyntheticSceneConfig, generate_scene

    scene = tmp_path / "scene"
    generate_scene(scene, SyntheticSceneConfig(seed=1, kind="object", num_views=4, width=96, height=72,
                                               write_known_cameras=True))
    logs: list[str] = []
    reconstruct(scene, load_config(["conditioning.knn_k=0", "fusion.method=points", "evaluation.enabled=false",
                                    "report.enabled=false", "progress=false"]), log=logs.append)
    assert any("conditioning.knn_k=0: KNN densification is off" in line for line in logs), logs


# ------------------------------------------------------------------------------------------ training
def _train_cfg(tmp_path, *overrides):
    from tests.helpers.training import compose, debug_overrides

    return compose(debug_overrides(tmp_path / "data", tmp_path / "out", *overrides))


def _truncated_checkpoint(tmp_path) -> Path:
    import torch

    good = tmp_path / "good.ckpt"
    torch.save({"state_dict": {"w": torch.zeros(1000)}, "murre": {}}, good)
    bad = tmp_path / "truncated.ckpt"
    bad.write_bytes(good.read_bytes()[:-40])
    return bad


def test_training_options_are_checked_before_anything_is_built(tmp_path):
    """WEAK training: a misspelt key (TypeError traceback), a missing / empty / truncated / garbage ckpt_path
    (tracebacks), data.batch_size=0 and an effective batch that is not a multiple (tracebacks): one line each,
    naming the key or the file."""
    from murre.training.config import train_options

    cases = [("+module.optimzer.lr=1e-4", ConfigError, "module.optimzer"),
             (f"ckpt_path={tmp_path / 'missing.ckpt'}", CheckpointError, "ckpt_path="),
             ("ckpt_path=''", CheckpointError, "ckpt_path is empty"),
             (f"ckpt_path={_truncated_checkpoint(tmp_path)}", CheckpointError, "truncated.ckpt: not a complete"),
             ("data.batch_size=0", ConfigError, "data.batch_size must be an integer >= 1"),
             ("effective_batch_size=3", ConfigError, "effective_batch_size=3 is not a multiple of data.batch_size=2")]
    garbage = tmp_path / "garbage.ckpt"
    garbage.write_bytes(b"\x00not a checkpoint" * 10)
    cases.append((f"ckpt_path={garbage}", CheckpointError, "garbage.ckpt: not a complete"))
    (tmp_path / "empty.ckpt").write_bytes(b"")
    cases.append((f"ckpt_path={tmp_path / 'empty.ckpt'}", CheckpointError, "checkpoint file is empty"))
    for override, error, words in cases:
        with pytest.raises(error) as e:
            train_options(_train_cfg(tmp_path, override))
        assert words in str(e.value) and len(str(e.value).splitlines()) == 1, (override, str(e.value))


def test_the_train_script_turns_them_into_one_line(tmp_path):
    """scripts/train.py: exit 2 and one line, in a subprocess (the script's behaviour; torch and Lightning load in
    it, ~8 s).  One case: every check above raises through the same UsageError -> one line rule."""
    base = ["experiment=debug", f"paths.data_dir={tmp_path / 'data'}", f"paths.log_dir={tmp_path / 'logs'}",
            f"hydra.run.dir={tmp_path / 'run'}", "logger=none"]
    _one_line_error(_script("train.py", *base, f"ckpt_path={_truncated_checkpoint(tmp_path)}", "+module.optimzer.lr=1"),
                    "module.optimzer")
    # the schema is checked before torch and Lightning load (Python's own list of the modules it imported)
    r = _script("train.py", *base, "+module.optimzer.lr=1", env={"PYTHONPROFILEIMPORTTIME": "1"})
    imported = {ln.rsplit("|", 1)[-1].strip() for ln in r.stderr.splitlines() if ln.startswith("import time:")}
    assert r.returncode == 2 and "unknown config key(s) module.optimzer" in r.stderr
    assert "murre.training.config" in imported and not {"torch", "pytorch_lightning"} & imported


def test_export_of_a_truncated_checkpoint_names_the_file(tmp_path, capsys):
    """WEAK training: scripts/export_pipeline.py on a truncated checkpoint said one line without the file."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("export_pipeline", REPO / "scripts" / "export_pipeline.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    bad = _truncated_checkpoint(tmp_path)
    assert script.main([str(bad), str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and str(bad) in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "out").exists()
