"""SIGTERM / SIGHUP / Ctrl-C in the command-line tools: a clean stop that releases what the run holds.

``pycolmap`` installs glog's *failure signal handler* when it is imported: it catches SIGTERM (what
``timeout``, ``kill`` and batch schedulers send), prints a native stack dump and kills the process with
the default action, so no Python ``finally`` runs (the work folder's lock stays).  :func:`install`
therefore imports pycolmap first and then installs Python handlers, which replace glog's:

* the handler raises :class:`Terminated` (a ``KeyboardInterrupt`` subclass carrying the signal) in the main
  thread, so ``finally`` blocks run (the lock is released, temporary files removed) and the entry point
  prints one line and exits with ``128 + signal`` (143 for SIGTERM, 130 for Ctrl-C);
* a long native call (COLMAP's feature extraction stops only between images) may delay that unwinding,
  so a watchdog thread waits ``grace`` seconds (``$MURRE_TERM_GRACE``, default 10) and then runs the
  registered emergency clean-ups (:func:`on_terminate`; the lock registers its release) and exits with
  ``os._exit``.  A second signal skips the wait.

:func:`cli` wraps an entry point's body: it installs the handlers and turns an interrupt into that line
and exit status.
"""
from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from typing import Callable, Iterator

__all__ = ["Terminated", "install", "installed", "on_terminate", "cli", "exit_status", "interrupt_message"]

_NAMES = {signal.SIGTERM: "SIGTERM", signal.SIGINT: "SIGINT (Ctrl-C)", signal.SIGHUP: "SIGHUP"}
_cleanups: dict[int, Callable[[], None]] = {}
_state = {"installed": False, "signalled": None, "grace": 10.0}
_lock = threading.Lock()


class Terminated(KeyboardInterrupt):
    """The process was asked to stop by a signal (``signum``)."""

    def __init__(self, signum: int):
        super().__init__(f"terminated by {_NAMES.get(signum, signum)}")
        self.signum = int(signum)


def _import_native_handlers() -> None:
    """Import the libraries that install native signal handlers on import, so ours come last and win.

    OpenCV goes first: with pycolmap's system ``libz`` loaded before OpenCV's bundled libpng, every
    ``cv2.imwrite`` of a PNG aborts in ``deflateEnd`` ("free(): invalid pointer"; measured with
    opencv-python-headless 4.x and pycolmap 4.0 wheels)."""
    try:
        import cv2  # noqa: F401
    except ImportError:  # pragma: no cover - OpenCV is a dependency
        pass
    try:
        import pycolmap  # noqa: F401  (glog's InstallFailureSignalHandler runs on import)
    except ImportError:  # pragma: no cover - pycolmap is a dependency
        pass


def on_terminate(fn: Callable[[], None]) -> Callable[[], None]:
    """Register ``fn`` to run if the watchdog has to end the process; returns an unregister function."""
    key = id(fn)
    with _lock:
        _cleanups[key] = fn

    def remove() -> None:
        with _lock:
            _cleanups.pop(key, None)
    return remove


def _run_cleanups() -> None:
    with _lock:
        fns = list(_cleanups.values())
    for fn in fns:
        try:
            fn()
        except Exception:  # noqa: BLE001 - best effort while exiting
            pass


def _watchdog(signum: int, grace: float) -> None:
    deadline = time.monotonic() + grace
    while time.monotonic() < deadline and _state["signalled"] == signum:
        time.sleep(0.1)
    if _state.get("finished"):
        return
    _run_cleanups()
    try:
        sys.stderr.write(f"error: {interrupt_message(signum)}; the current step did not stop within "
                         f"{grace:g} s and was abandoned\n")
        sys.stderr.flush()
    except Exception:  # noqa: BLE001
        pass
    os._exit(128 + signum)


def _handler(signum: int, frame) -> None:
    if _state["signalled"] is not None:  # a second signal: stop waiting for the main thread
        _state["signalled"] = -1
        return
    _state["signalled"] = signum
    threading.Thread(target=_watchdog, args=(signum, _state["grace"]), name="murre-terminate",
                     daemon=True).start()
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise Terminated(signum)


def install(grace: float | None = None) -> None:
    """Install the handlers (idempotent; main thread only).  See the module docstring."""
    if threading.current_thread() is not threading.main_thread():
        return
    if grace is None:
        try:
            grace = float(os.environ.get("MURRE_TERM_GRACE", "10"))
        except ValueError:
            grace = 10.0
    _state["grace"] = max(0.0, grace)
    _import_native_handlers()
    for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT):
        signal.signal(sig, _handler)
    _state["installed"] = True


def installed() -> bool:
    """Whether our handler is the process's SIGTERM handler (at the Python level)."""
    return signal.getsignal(signal.SIGTERM) is _handler


def exit_status(e: BaseException) -> int:
    return 128 + int(getattr(e, "signum", signal.SIGINT))


def interrupt_message(signum: int) -> str:
    return f"interrupted by {_NAMES.get(signum, f'signal {signum}')}"


@contextlib.contextmanager
def cli(resume_hint: str = "finished stages and views are kept; rerun to resume") -> Iterator[None]:
    """``with signals.cli(): main()``: handlers installed; an interrupt ends with one line on stderr and
    exit status ``128 + signal``."""
    install()
    try:
        yield
    except KeyboardInterrupt as e:
        signum = int(getattr(e, "signum", signal.SIGINT))
        _state["finished"] = True
        print(f"error: {interrupt_message(signum)} ({resume_hint})", file=sys.stderr, flush=True)
        sys.exit(exit_status(e))
    finally:
        _state["finished"] = True
