"""The teacher of a distillation run: a given checkpoint, or one trained once, reproducibly, and cached.

``experiment=tiny_lcm`` distils the ``experiment=tiny_synthetic`` model.  Its ``lcm_teacher`` block says
where that model comes from:

* ``checkpoint``: a training checkpoint (``<run>/checkpoints/last.ckpt``, exported here) or an exported
  pipeline folder;
* otherwise the teacher is trained by ``scripts/train.py experiment=<experiment> <overrides>`` in a
  subprocess (the overrides fix the number of steps, so a rerun gives the same model) and exported.
  It is cached under ``cache_dir/<fingerprint>``; the fingerprint covers the teacher's composed config
  and the bytes of a few of its training samples, so a change of the data or the conditioning code
  trains a new teacher instead of reusing a stale one.

The exported folder is what ``train_model=murre`` (:func:`murre.training.components.from_murre`) loads.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from murre.core.errors import ConfigError
from murre.core.schema import build_options
from murre.training.config import TeacherOptions, repo_root

__all__ = ["ensure_teacher", "teacher_fingerprint", "samples_digest"]

SAMPLE_KEYS = ("image", "dense", "distance", "depth", "depth_valid", "sparse_depth")


def samples_digest(datasets: Sequence, count: int = 4, seed: int = 0) -> str:
    """sha256 of the first ``count`` samples of the first dataset (what the conditioning code produced)."""
    h = hashlib.sha256()
    if datasets:
        ds = datasets[0]
        for i in range(min(count, len(ds))):
            s = ds[(i, seed + i)]
            for k in SAMPLE_KEYS:
                if k in s:
                    h.update(k.encode())
                    h.update(np.ascontiguousarray(s[k]).tobytes())
    return h.hexdigest()


def _train_command(repo: Path, experiment: str, overrides: Sequence[str], data_dir: str, run_dir: Path) -> list[str]:
    return [sys.executable, str(repo / "scripts" / "train.py"), f"experiment={experiment}", *overrides,
            f"paths.data_dir={data_dir}", f"hydra.run.dir={run_dir}"]


def teacher_fingerprint(repo: Path, experiment: str, overrides: Sequence[str], data_dir: str, digest: str) -> str:
    """Hash of the teacher's composed config (``scripts/train.py ... --cfg job``) and the samples digest."""
    cmd = _train_command(repo, experiment, overrides, data_dir, Path("RUN_DIR")) + ["--cfg", "job"]
    res = subprocess.run(cmd, capture_output=True, text=True, env=_env(repo))
    if res.returncode != 0:
        tail = (res.stderr or res.stdout).strip().splitlines()[-1:] or ["(no output)"]
        raise RuntimeError(f"could not compose the teacher config ({' '.join(cmd[2:])}): {tail[0]}")
    h = hashlib.sha256()
    h.update(res.stdout.encode())
    h.update(digest.encode())
    return h.hexdigest()[:16]


def _env(repo: Path) -> dict:
    env = dict(os.environ)
    env.setdefault("MURRE_ROOT", str(repo))
    env["PYTHONPATH"] = os.pathsep.join([str(repo)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    return env


def _export(ckpt: Path, out: Path) -> Path:
    from murre.training.export import export_pipeline  # lazy: torch

    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    export_pipeline(ckpt, tmp)
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)  # atomic: a folder with model_index.json is complete
    return out


def ensure_teacher(spec, datamodule=None, data_dir: str | None = None, repo: str | Path | None = None,
                   log: Callable[[str], None] = print) -> Path:
    """The exported teacher folder described by ``spec`` (see the module docstring); trains it if needed.

    ``spec``: :class:`murre.training.config.TeacherOptions` (or a mapping of its keys: ``checkpoint``
    (optional), ``experiment``, ``overrides``, ``cache_dir``).
    ``datamodule``: the distillation run's (prepared here) for the samples digest; ``data_dir``: the
    teacher run's ``paths.data_dir``.
    """

    repo = Path(repo or repo_root())
    spec = spec if isinstance(spec, TeacherOptions) else build_options(TeacherOptions, spec, "teacher")
    if not spec.cache_dir:
        raise ConfigError("teacher.cache_dir is not set")
    ckpt = spec.checkpoint
    if ckpt:
        p = Path(ckpt)
        if p.is_dir():
            if not (p / "model_index.json").is_file():
                raise FileNotFoundError(f"{p}: not a pipeline folder (no model_index.json); give a checkpoint "
                                        f"file or an exported folder")
            return p
        if not p.is_file():
            raise FileNotFoundError(f"{p}: teacher checkpoint not found")
        st = p.stat()
        key = hashlib.sha256(f"{p.resolve()}:{st.st_size}:{st.st_mtime_ns}".encode()).hexdigest()[:16]
        out = Path(spec.cache_dir) / f"exported-{key}" / "pipeline"
        if not (out / "model_index.json").is_file():
            out.parent.mkdir(parents=True, exist_ok=True)
            log(f"teacher: exporting {p}")
            _export(p, out)
        return out

    experiment = str(spec.experiment)
    overrides = [str(o) for o in spec.overrides]
    if data_dir is None:
        raise ValueError("ensure_teacher needs data_dir (the teacher run's paths.data_dir)")
    digest = ""
    if datamodule is not None:
        datamodule.prepare_data()
        datamodule.setup("fit")
        digest = samples_digest(datamodule.train_sets, seed=int(getattr(datamodule, "seed", 0)))
    fp = teacher_fingerprint(repo, experiment, overrides, data_dir, digest)
    root = Path(spec.cache_dir) / f"{experiment}-{fp}"
    out = root / "pipeline"
    info_file = root / "teacher.json"
    if (out / "model_index.json").is_file() and info_file.is_file():
        log(f"teacher: reusing {out} ({json.loads(info_file.read_text()).get('command', '')})")
        return out
    run_dir = root / "run"
    shutil.rmtree(run_dir, ignore_errors=True)
    root.mkdir(parents=True, exist_ok=True)
    cmd = _train_command(repo, experiment, overrides, data_dir, run_dir)
    shown = "python scripts/train.py " + " ".join(cmd[2:-1])
    log(f"teacher: training it once ({shown}); cached in {root}")
    t0 = time.perf_counter()
    res = subprocess.run(cmd, env=_env(repo))
    if res.returncode != 0:
        raise RuntimeError(f"teacher training failed (exit status {res.returncode}): {shown}; log in {run_dir}")
    last = run_dir / "checkpoints" / "last.ckpt"
    if not last.is_file():
        raise RuntimeError(f"teacher training wrote no {last}")
    _export(last, out)
    metrics_file = run_dir / "metrics.json"
    info = {"command": shown, "fingerprint": fp, "samples_digest": digest,
            "train_seconds": round(time.perf_counter() - t0, 1),
            "metrics": json.loads(metrics_file.read_text()) if metrics_file.is_file() else None}
    tmp = info_file.with_suffix(".tmp")
    tmp.write_text(json.dumps(info, indent=2, default=float) + "\n")
    tmp.replace(info_file)
    return out
