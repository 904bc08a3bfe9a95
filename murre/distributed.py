"""Process groups for the embarrassingly parallel stages (depth per view) on accelerate's state.

Under ``accelerate launch`` / ``torchrun`` (``WORLD_SIZE`` > 1 in the environment) every process builds
:class:`ViewGroup` from ``accelerate.PartialState``: views are split with ``split_between_processes``
(contiguous, balanced), each rank writes its own views (atomic, resumable per-view files) and
:meth:`ViewGroup.barrier` is ``wait_for_everyone``.  Without a launcher there is no group (one process,
the default).  ``spawn_group`` is the thin local fallback (``depth.num_processes=N`` without a launcher):
it spawns N processes that set up the same environment a launcher would and run the same code.

Multi-node: the work folder must be on a file system every node sees.
"""
from __future__ import annotations

import datetime
import os
import socket
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

__all__ = ["ViewGroup", "launched", "view_group", "spawn_group", "LAUNCH_ENV"]

LAUNCH_ENV = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")


def launched() -> bool:
    """True inside a multi-process launch (accelerate launch, torchrun, srun with the env set)."""
    try:
        return int(os.environ.get("WORLD_SIZE", "1")) > 1
    except ValueError:
        return False


@dataclass
class ViewGroup:
    state: Any  # accelerate.PartialState

    @property
    def rank(self) -> int:
        return int(self.state.process_index)

    @property
    def world(self) -> int:
        return int(self.state.num_processes)

    @property
    def local_rank(self) -> int:
        return int(self.state.local_process_index)

    @property
    def is_main(self) -> bool:
        return bool(self.state.is_main_process)

    @property
    def device(self) -> str | None:
        """``cuda:<local rank>`` when this rank has a GPU, else None (keep the configured device)."""
        d = getattr(self.state, "device", None)
        return str(d) if d is not None and getattr(d, "type", "cpu") == "cuda" else None

    def split(self, items: Sequence) -> list:
        """This rank's share of ``items`` (accelerate's ``split_between_processes``: contiguous, balanced,
        every item in exactly one share)."""
        with self.state.split_between_processes(list(items)) as mine:
            return list(mine)

    def barrier(self) -> None:
        self.state.wait_for_everyone()


def view_group(timeout_s: float = 6 * 3600) -> ViewGroup | None:
    """The launched process group (None without a launcher).  ``timeout_s`` bounds every barrier: the other
    ranks wait at the first one while rank 0 runs SfM."""
    if not launched():
        return None
    import torch
    from accelerate import PartialState

    timeout = datetime.timedelta(seconds=float(timeout_s))
    cpu = not torch.cuda.is_available() or os.environ.get("ACCELERATE_USE_CPU", "").lower() in ("1", "true")
    if cpu:  # accelerate needs cpu=True to form a CPU group (gloo) instead of staying single-process
        return ViewGroup(PartialState(cpu=True, backend="gloo", timeout=timeout))
    return ViewGroup(PartialState(timeout=timeout))


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _die_with_parent(parent: int) -> None:
    """A spawned worker must not outlive its parent (``kill -9`` of the parent would leave it running):
    on Linux the kernel sends it SIGKILL when the parent dies (``PR_SET_PDEATHSIG``); everywhere a daemon
    thread also checks the parent pid once a second."""
    import threading

    if sys.platform.startswith("linux"):
        try:
            import ctypes
            import signal as _signal

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(_signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):  # pragma: no cover - no prctl
            pass
    if os.getppid() != parent:  # the parent died before the line above
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(1)
    threading.Thread(target=watch, name="murre-parent-watch", daemon=True).start()


def _spawned(rank: int, world: int, port: int, fn: Callable, args: tuple, queue, parent: int | None = None) -> None:
    if parent is not None:  # first, before torch and accelerate load
        _die_with_parent(parent)
    os.environ.update({"RANK": str(rank), "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank),
                       "LOCAL_WORLD_SIZE": str(world), "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    try:
        from accelerate import PartialState

        group = ViewGroup(PartialState(cpu=True, backend="gloo", timeout=datetime.timedelta(hours=6)))  # barriers only
        queue.put((rank, "ok", fn(group, *args)))
    except BaseException as e:  # noqa: BLE001 - reported to the parent as one line
        msg = str(e).splitlines()[0] if str(e) else ""
        queue.put((rank, "error", msg if isinstance(e, ValueError) else f"process {rank}: {type(e).__name__}: {msg}"))
        raise SystemExit(1)


def spawn_group(world: int, fn: Callable, *args) -> list:
    """Run ``fn(group, *args)`` in ``world`` spawned processes forming one gloo group (the environment of a
    launch on this machine); returns their results by rank.  The processes die with this one
    (:func:`_die_with_parent`), even after a ``kill -9`` of it.  A process that fails or dies raises
    ``RuntimeError`` with its one-line message; the others are stopped."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    queue = ctx.SimpleQueue()
    port = _free_port()
    procs = [ctx.Process(target=_spawned, args=(r, world, port, fn, args, queue, os.getpid()), name=f"murre-rank-{r}", daemon=True)
             for r in range(world)]
    for p in procs:
        p.start()
    results: dict[int, tuple] = {}
    try:
        while len(results) < world:
            alive = [p for p in procs if p.is_alive()]
            while not queue.empty():
                r, status, payload = queue.get()
                results[r] = (status, payload)
                if status != "ok":
                    raise RuntimeError(payload)
            if len(results) < world and not alive:
                dead = next(r for r in range(world) if r not in results)
                raise RuntimeError(f"process {dead} died (exit code {procs[dead].exitcode})")
            for p in alive:
                p.join(timeout=0.05)
    finally:
        for p in procs:
            if p.is_alive() and len(results) < world:
                p.terminate()
            p.join()
    return [results[r][1] for r in range(world)]
