"""The work folder's lock, ``WORK/.lock``: one writing process per work folder.

Every entry point that writes into a work folder takes it (reconstruct, SfM, the depth script, fusion): a
second process stops with a one-line error naming the lock and the pid that holds it.  The lock is an
``flock`` on the file (atomic, released by the kernel when the process dies, even by SIGKILL or SIGABRT)
plus the holder's pid and command in it (for the message, and so that a live process of an earlier version,
which wrote only the pid, is respected too).  A lock file whose process is gone is taken over.

Taking it again in the same process nests (``reconstruct`` holds it while its SfM and fusion stages take it
too); the file goes when the outermost holder releases it.  While held, the release is registered with
:mod:`murre.core.signals`, so even a stop that cannot unwind (a long native call) removes it.
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import sys
import threading
from pathlib import Path
from typing import Iterator

from murre.core import signals
from murre.core.atomic import ensure_dir, os_error_message
from murre.core.errors import OutputError, SceneError

__all__ = ["WorkLock", "work_lock", "LOCK_NAME"]

LOCK_NAME = ".lock"
_held: dict[str, "WorkLock"] = {}  # lock path -> the holder in this process
_guard = threading.Lock()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _read(fd: int) -> dict:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        doc = json.loads(os.read(fd, 1 << 16).decode("utf-8") or "{}")
        return doc if isinstance(doc, dict) else {}
    except (OSError, ValueError):
        return {}


def _who(doc: dict) -> str:
    cmd = doc.get("cmd")
    return f"pid {doc.get('pid')}" + (f": {cmd}" if cmd else "")


class WorkLock:
    """``WORK/.lock``; :meth:`acquire` raises :class:`SceneError` while another live process holds it."""

    def __init__(self, work: Path | str):
        self.path = Path(work) / LOCK_NAME
        self._fd: int | None = None
        self._depth = 0
        self._unregister = None

    def acquire(self) -> "WorkLock":
        key = str(self.path.absolute())
        with _guard:
            outer = _held.get(key)
            if outer is not None:  # this process holds it already: nest
                outer._depth += 1
                return outer
            ensure_dir(self.path.parent)
            self._take()
            self._depth = 1
            _held[key] = self
        self._unregister = signals.on_terminate(self._remove_file)
        return self

    def _take(self) -> None:
        me = {"pid": os.getpid(), "host": socket.gethostname(), "cmd": Path(sys.argv[0]).name if sys.argv else ""}
        for _ in range(10):  # the file may be replaced between open and flock by a holder releasing it
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
            except OSError as e:
                raise OutputError(os_error_message(e, self.path, "cannot create the lock")) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                other = _read(fd)
                os.close(fd)
                raise SceneError(f"{self.path}: another murre run ({_who(other)}) is writing to this folder; "
                                 f"wait for it to finish or stop it") from None
            except OSError:  # a file system without flock: the pid alone decides, as before
                pass
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except OSError:
                same = False
            if not same:  # released and removed meanwhile: lock the new file
                os.close(fd)
                continue
            other = _read(fd)
            pid = other.get("pid")
            if (other.get("host") == me["host"] and isinstance(pid, int) and pid != os.getpid()
                    and _alive(pid)):  # a live holder that does not flock (an earlier version)
                os.close(fd)
                raise SceneError(f"{self.path}: another murre run ({_who(other)}) is writing to this folder; "
                                 f"wait for it to finish or stop it")
            try:
                os.ftruncate(fd, 0)
                os.lseek(fd, 0, os.SEEK_SET)
                os.write(fd, json.dumps(me).encode())
            except OSError as e:
                os.close(fd)
                raise OutputError(os_error_message(e, self.path, "cannot write the lock")) from None
            self._fd = fd
            return
        raise SceneError(f"{self.path}: the lock keeps changing; another murre run is starting on this folder")

    def _remove_file(self) -> None:
        with contextlib.suppress(OSError):
            if self._fd is not None and os.fstat(self._fd).st_ino == os.stat(self.path).st_ino:
                self.path.unlink()

    def release(self) -> None:
        key = str(self.path.absolute())
        with _guard:
            holder = _held.get(key)
            if holder is None:
                return
            holder._depth -= 1
            if holder._depth > 0:
                return
            del _held[key]
            if holder._unregister is not None:
                holder._unregister()
                holder._unregister = None
            holder._remove_file()
            if holder._fd is not None:
                with contextlib.suppress(OSError):
                    os.close(holder._fd)  # (closing drops the flock)
                holder._fd = None

    def __enter__(self) -> "WorkLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


@contextlib.contextmanager
def work_lock(work: Path | str) -> Iterator[WorkLock]:
    """``with work_lock(WORK): ...``: the work folder's lock for the block (nested in this process)."""
    lock = WorkLock(work)
    lock.acquire()
    try:
        yield lock
    finally:
        lock.release()
