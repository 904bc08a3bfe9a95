"""Expensive, deterministic test inputs built once and shared: by the tests of a session, by pytest-xdist's
workers (separate processes, so each would otherwise build its own session fixtures) and by later sessions.

A build lives in pytest's cache folder, ``.pytest_cache/d/murre-<name>/<key>/``, where ``key`` is a
fingerprint of everything the result depends on: the build's own parameters, the input files (names, sizes,
mtimes) and the source of the murre packages that compute it.  A file lock lets the first worker build while
the others wait, then reuse it; a build that died half-way (no completion marker) is thrown away and redone,
and builds of an older key are removed.  Consumers must treat a build as read-only (copy it to modify it).
"""
from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path
from typing import Callable, Iterable

import pytest
from filelock import FileLock

from murre.core.fingerprint import fingerprint

__all__ = ["code_fingerprint", "copy_sfm_work", "files_fingerprint", "shared_build", "shared_root"]

REPO = Path(__file__).resolve().parents[2]
COMPLETE = ".complete"


def code_fingerprint(*packages: str) -> str:
    """Fingerprint of the source of these murre sub-packages (``"sfm"`` is ``murre/sfm/``; ``""`` is all of
    murre).  Per the import layers (tests/test_import_graph.py) a stage depends only on the layers below it,
    so a build of SfM lists core, scene, depth and sfm and survives an edit of fusion."""
    h = hashlib.sha1()
    for pkg in packages or ("",):
        base = REPO / "murre" / pkg
        files = sorted(base.rglob("*.py")) if base.is_dir() else [base.with_suffix(".py")]
        for p in files:
            h.update(str(p.relative_to(REPO)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


def files_fingerprint(paths: Iterable[Path]) -> str:
    """Fingerprint of input files or folders by name, size and modification time (the data are not hashed)."""
    out = []
    for root in map(Path, paths):
        for p in sorted([root, *root.rglob("*")] if root.is_dir() else [root]):
            st = p.stat()
            out.append([str(p), st.st_size, st.st_mtime_ns])
    return fingerprint(out)


def shared_root(request: pytest.FixtureRequest, name: str) -> Path:
    """The folder all workers of all sessions share for ``name``: pytest's cache, or (cache plugin off)
    the session's temporary root common to the xdist workers."""
    cache = getattr(request.config, "cache", None)
    if cache is not None:
        return Path(cache.mkdir(f"murre-{name}"))
    base = request.getfixturevalue("tmp_path_factory").getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):  # each worker's basetemp is <session root>/popen-gwN
        base = base.parent
    root = base / f"murre-{name}"
    root.mkdir(parents=True, exist_ok=True)
    return root


def shared_build(request: pytest.FixtureRequest, name: str, key: object, build: Callable[[Path], None]) -> Path:
    """The folder of build ``name`` for ``key`` (any JSON-able value; fingerprinted), made by ``build(folder)``
    once; every other caller, in any worker or later session, waits for it and gets the same folder."""
    root = shared_root(request, name)
    folder = root / fingerprint(key)
    with FileLock(str(root / ".lock")):
        if not (folder / COMPLETE).is_file():
            for old in root.iterdir():  # older keys and a half-written build of this one
                if old.is_dir():
                    shutil.rmtree(old)
            folder.mkdir()
            build(folder)
            (folder / COMPLETE).write_text(f"{key}\n")
    return folder


def copy_sfm_work(work: Path, dst: Path) -> Path:
    """A new work folder holding a copy of ``work``'s SfM stage (``sfm/``, ``sparse/``; mtimes kept, so the
    stage cache finds it valid): a run there recomputes depth and what follows, not SfM."""
    dst.mkdir(parents=True)
    for sub in ("sfm", "sparse"):
        shutil.copytree(work / sub, dst / sub, symlinks=True)
    return dst
