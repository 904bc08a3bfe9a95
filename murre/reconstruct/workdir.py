"""The work folder's infrastructure (its fingerprints are :func:`murre.core.fingerprint.fingerprint`): JSON read back and written atomically, the
``WORK/.lock`` of the running process, and the removal of what a run that died left half-written."""
from __future__ import annotations

import os
import shutil
import socket
from pathlib import Path

from murre.core import signals
from murre.core.atomic import atomic_json, read_json
from murre.scene import SceneError


def _atomic_json(path: Path, obj) -> None:
    atomic_json(path, obj)


def _read_json(path: Path) -> dict | None:
    doc = read_json(path)
    return doc if isinstance(doc, dict) else None



class _Lock:
    """``WORK/.lock`` with the owner's pid: a second run on the same folder stops with a one-line error;
    the lock of a run that died (its pid is gone) is taken over.  While held, the release is registered
    with :mod:`murre.core.signals`, so even a stop that cannot unwind (a long native call) removes it."""

    def __init__(self, work: Path):
        self.path = work / ".lock"
        self._unregister = None

    def acquire(self) -> None:
        me = {"pid": os.getpid(), "host": socket.gethostname()}
        if self.path.exists():
            other = _read_json(self.path) or {}
            pid = other.get("pid")
            if other.get("host") == me["host"] and isinstance(pid, int) and pid != os.getpid() and _alive(pid):
                raise SceneError(f"{self.path}: another reconstruction (pid {pid}) is running on this folder")
        _atomic_json(self.path, me)
        self._unregister = signals.on_terminate(self.release)

    def release(self) -> None:
        if self._unregister is not None:
            self._unregister()
            self._unregister = None
        other = _read_json(self.path) or {}
        if other.get("pid") == os.getpid() and self.path.exists():
            try:
                self.path.unlink()
            except OSError:
                pass


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _cleanup_leftovers(work: Path) -> int:
    """Remove temporary files/folders (``.tmp_*``) a dead run left in the work folder (SfM's own excepted)."""
    n = 0
    roots = [work, work / "depth", work / "report_files"]
    for root in roots:
        if not root.is_dir():
            continue
        it = root.rglob(".tmp_*") if root.name == "depth" else root.glob(".tmp_*")
        for p in list(it):
            try:
                shutil.rmtree(p) if p.is_dir() else p.unlink()
                n += 1
            except OSError:
                pass
    return n
