"""Process groups for the embarrassingly parallel stages (depth per view) on accelerate's state.

Under ``accelerate launch`` / ``torchrun`` (``WORLD_SIZE`` > 1 in the environment) every process builds
:class:`ViewGroup` from ``accelerate.PartialState``: views are split with ``split_between_processes``
(contiguous, balanced), each rank writes its own views (atomic, resumable per-view files).  Without a
launcher there is no group (one process, the default).  ``spawn_group`` is the thin local fallback
(``depth.num_processes=N`` without a launcher): it spawns N processes that set up the same environment a
launcher would and run the same code.

Failures reach every rank.  The ranks meet only at :meth:`ViewGroup.exchange` points (instead of bare
barriers), where each one hands in a status (ok, or the one-line message of its error) and a payload
(``all_gather_object``).  A rank that fails enters the next point with its error (:meth:`ViewGroup.guard`
around a rank's whole part does that), so the ranks waiting there learn of it at once and stop with a
one-line :class:`GroupError` naming the failed process and its message; the failed rank raises its own error
as usual.  A rank that dies (``kill -9``, out of memory) closes its connections: the others' exchange fails
at once (same host) or after the group's timeout (a lost node), ``depth.barrier_timeout_s``, again one line.
The timeout also bounds how long the other ranks wait for rank 0's SfM at the first point.  After the run's
last point (``steps``) the process group is destroyed at once (:meth:`ViewGroup.close`), not at interpreter
exit, where gloo's teardown could abort a rank that had finished.

Multi-node: the work folder must be on a file system every node sees.
"""
from __future__ import annotations

import atexit
import ctypes
import datetime
import multiprocessing as mp
import os
import signal
import socket
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Sequence

from murre.core.cli import skip_teardown
from murre.core.errors import UsageError
from murre.core.signals import interrupt_message

__all__ = ["GroupError", "ViewGroup", "launched", "single_process_note", "view_group", "spawn_group", "LAUNCH_ENV", "DEFAULT_TIMEOUT_S"]

LAUNCH_ENV = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")
DEFAULT_TIMEOUT_S = 6 * 3600.0  # the other ranks wait at the first exchange while rank 0 runs SfM


class GroupError(UsageError):
    """Another process of the group failed, died or stopped answering (one line naming it)."""


def error_line(e: BaseException) -> str:
    """The one-line message a rank hands to the others for its error."""
    if isinstance(e, KeyboardInterrupt):

        return interrupt_message(int(getattr(e, "signum", 2)))
    msg = str(e).splitlines()[0].strip() if str(e).strip() else ""
    if isinstance(e, SystemExit):
        msg = msg.removeprefix("error: ") if msg else f"exit status {e.code}"
        return msg
    if isinstance(e, ValueError):  # UsageError and plain ValueErrors: their one-line message
        return msg or type(e).__name__
    return f"{type(e).__name__}: {msg}" if msg else type(e).__name__


def launched() -> bool:
    """True inside a multi-process launch (accelerate launch, torchrun, srun with the env set)."""
    try:
        return int(os.environ.get("WORLD_SIZE", "1")) > 1
    except ValueError:
        return False


def _env_int(name: str) -> int | None:
    try:
        return int(os.environ[name])
    except (KeyError, ValueError):
        return None


def single_process_note() -> str | None:
    """One line when the environment says a distributed launch was intended but this run is one process, else
    None.  ``accelerate launch --num_processes N`` without ``--multi_gpu`` on a machine without GPUs falls back
    to its simple launcher: one process with ``MASTER_ADDR`` / ``MASTER_PORT`` set and no ``WORLD_SIZE``;
    Slurm's ``SLURM_NTASKS`` > 1 without a launcher is the same story."""
    if launched():
        return None
    world = _env_int("WORLD_SIZE")
    ntasks = _env_int("SLURM_NTASKS")
    if world is None and "MASTER_ADDR" in os.environ and "MASTER_PORT" in os.environ:
        why = "MASTER_ADDR/MASTER_PORT are set (a launcher's variables) but WORLD_SIZE is not"
    elif world is None and ntasks is not None and ntasks > 1:
        why = f"SLURM_NTASKS={ntasks} but WORLD_SIZE is not set"
    else:
        return None
    return (f"note: one process runs every view: {why}; for several processes use accelerate launch --multi_gpu "
            f"(also on CPUs) or torchrun --nproc-per-node N, or depth.num_processes=N without a launcher")


@dataclass
class ViewGroup:
    """The ranks of one run.  ``steps``: how many :meth:`exchange` points the run's protocol has (every rank
    enters each once, in order), so that a failing rank knows whether the others still wait for it."""

    state: Any  # accelerate.PartialState
    timeout_s: float = DEFAULT_TIMEOUT_S
    steps: int | None = None
    timeout_key: str = "depth.barrier_timeout_s"  # how the user sets the timeout (named in the messages)
    closed: bool = False  # an exchange reported a failure (or failed): no further exchange
    status_group: Any = None  # a gloo group for the exchanges when the main one is NCCL (None: the default group)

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

    def exchange(self, what: str, payload: Any = None, error: str | None = None) -> list:
        """Meet the other ranks at point ``what``: each hands in ``error`` (None: ok) and a picklable
        ``payload``; returns the payloads by rank.  Raises :class:`GroupError` when another rank handed in an
        error (naming the first such rank and its message: this rank stops too) or when the exchange itself
        fails (a rank died, or none answered within the timeout).  With ``error`` set it returns instead of
        raising for the others' errors (the caller raises its own)."""
        import torch.distributed as dist

        if self.closed:
            raise GroupError(f"process {self.rank} of {self.world}: the process group stopped after a failure")
        got: list = [None] * self.world
        try:
            dist.all_gather_object(got, (error, payload), group=self.status_group)
        except Exception as e:  # noqa: BLE001 - gloo/NCCL errors: a lost peer or the timeout
            self.closed = True
            _exit_without_teardown()
            raise GroupError(self._lost_message(what, e)) from None
        if self.steps is not None:
            self.steps -= 1
            if self.steps <= 0:  # the run's last meeting point: nothing more goes over the group
                self.close()
        failed = [(r, g[0]) for r, g in enumerate(got) if g[0] is not None]
        if failed:
            self.closed = True
            if error is None:
                r, msg = failed[0]
                raise GroupError(f"process {r} of {self.world} failed: {msg}")
        return [g[1] for g in got]

    def close(self) -> None:
        """Destroy the process group now, while the interpreter is alive.  Left to interpreter exit, gloo's
        group (and the work objects its last collective left) is torn down after Python's finalisation has
        begun, and a rank that leaves first then aborts (``terminate called without an active exception``,
        SIGABRT instead of exit status 0: 2 in 30 runs of two ranks that meet twice and exit).  Destroying the
        group here was not enough (CI, 2026-12-20: one abort of rank 1 in gloo's worker thread after
        ``destroy_process_group``), so the rank's script also ends without finalisation
        (:func:`murre.core.cli.skip_teardown`).  Idempotent; never raises."""
        import torch.distributed as dist

        if self.closed and not dist.is_initialized():
            return
        self.closed = True
        try:
            if dist.is_initialized():
                dist.destroy_process_group()  # every group, the gloo status group included
        except Exception:  # noqa: BLE001 - already torn down: nothing left to close
            pass
        skip_teardown()  # and the rank's script ends without Python's finalisation (see skip_teardown)

    def broadcast(self, what: str, payload: Any = None) -> Any:
        """:meth:`exchange` returning rank 0's payload (rank 0 hands it to every rank)."""
        return self.exchange(what, payload if self.is_main else None)[0]

    def barrier(self, what: str = "barrier") -> None:
        """Wait for every rank (an :meth:`exchange` without payload: failures reach every rank)."""
        self.exchange(what)

    def fail(self, e: BaseException) -> None:
        """This rank failed with ``e``: if the others still wait at (or head for) an exchange point, enter it
        with the error so that they stop at once.  Never raises (the caller re-raises ``e``)."""
        if self.closed or (self.steps is not None and self.steps <= 0):
            return
        try:
            self.exchange("failure", error=error_line(e))
        except BaseException:  # noqa: BLE001 - the others are gone: nothing to tell them
            pass
        self.closed = True

    @contextmanager
    def guard(self) -> Iterator["ViewGroup"]:
        """Around a rank's whole part in a run: an error escaping it is handed to the others first
        (:meth:`fail`), then re-raised."""
        try:
            yield self
        except BaseException as e:
            self.fail(e)
            raise

    def _lost_message(self, what: str, e: BaseException) -> str:
        detail = str(e).splitlines()[0].strip() if str(e).strip() else type(e).__name__
        if "]" in detail[:120]:  # gloo prefixes its source location: "[.../pair.cc:537] Read error ..."
            detail = detail.split("]", 1)[1].strip()
        detail = detail.split(". This is typically")[0]
        return (f"process {self.rank} of {self.world}: lost the other processes at {what!r} ({detail}): a process "
                f"died, was killed or did not answer within {self.timeout_key}={self.timeout_s:g} s")


def _exit_without_teardown() -> None:
    """After a failed exchange the timed-out operation may still be pending on gloo's own thread, which then
    touches Python objects while the interpreter shuts down and aborts the process (``terminate called
    without an active exception``, SIGABRT instead of the error's exit status).  So this process ends, once
    its error has been reported and its ``finally`` blocks have run, with ``os._exit`` at interpreter exit
    (streams flushed; exit status 2, the status of the scripts' one-line errors)."""

    def leave() -> None:
        for f in (sys.stdout, sys.stderr):
            try:
                f.flush()
            except Exception:  # noqa: BLE001
                pass
        os._exit(2)

    if not _state.get("exit_registered"):
        _state["exit_registered"] = True
        atexit.register(leave)


_state: dict = {}


def view_group(timeout_s: float = DEFAULT_TIMEOUT_S, steps: int | None = None,
               timeout_key: str = "depth.barrier_timeout_s") -> ViewGroup | None:
    """The launched process group (None without a launcher).  ``timeout_s`` bounds every exchange (the other
    ranks wait at the first one while rank 0 runs SfM); ``steps``: the run's number of exchange points."""
    if not launched():
        note = single_process_note()
        if note is not None:
            print(note, file=sys.stderr, flush=True)
        return None
    import torch
    from accelerate import PartialState

    timeout = datetime.timedelta(seconds=float(timeout_s))
    cpu = not torch.cuda.is_available() or os.environ.get("ACCELERATE_USE_CPU", "").lower() in ("1", "true")
    if cpu:  # accelerate needs cpu=True to form a CPU group (gloo) instead of staying single-process
        return ViewGroup(PartialState(cpu=True, backend="gloo", timeout=timeout), float(timeout_s), steps, timeout_key)
    state = PartialState(timeout=timeout)
    status = None
    import torch.distributed as dist

    if dist.is_initialized() and dist.get_backend() != "gloo":
        # the meeting points go over gloo (CPU, small pickles): a timeout or a lost peer is then a Python
        # error here, where NCCL's watchdog would end the process without the one-line message
        status = dist.new_group(backend="gloo", timeout=timeout)
    return ViewGroup(state, float(timeout_s), steps, timeout_key, status_group=status)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _die_with_parent(parent: int) -> None:
    """A spawned worker must not outlive its parent (``kill -9`` of the parent would leave it running):
    on Linux the kernel sends it SIGKILL when the parent dies (``PR_SET_PDEATHSIG``); everywhere a daemon
    thread also checks the parent pid once a second."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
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


def _spawned(rank: int, world: int, port: int, fn: Callable, args: tuple, queue, parent: int | None = None,
             timeout_s: float = DEFAULT_TIMEOUT_S) -> None:
    if parent is not None:  # first, before torch and accelerate load
        _die_with_parent(parent)
    os.environ.update({"RANK": str(rank), "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank),
                       "LOCAL_WORLD_SIZE": str(world), "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    try:
        from accelerate import PartialState

        state = PartialState(cpu=True, backend="gloo", timeout=datetime.timedelta(seconds=float(timeout_s)))
        group = ViewGroup(state, float(timeout_s), steps=1)  # fn meets the others once (all views written)
        with group.guard():
            result = fn(group, *args)
        queue.put((rank, "ok", result))
    except BaseException as e:  # noqa: BLE001 - reported to the parent as one line
        if isinstance(e, GroupError):  # another rank's failure (it reports its own) or a lost rank
            queue.put((rank, "peer", str(e)))
        else:
            msg = error_line(e)
            queue.put((rank, "error", msg if isinstance(e, ValueError) else f"process {rank}: {msg}"))
        raise SystemExit(1)


def spawn_group(world: int, fn: Callable, *args, timeout_s: float = DEFAULT_TIMEOUT_S) -> list:
    """Run ``fn(group, *args)`` in ``world`` spawned processes forming one gloo group (the environment of a
    launch on this machine); returns their results by rank.  The processes die with this one
    (:func:`_die_with_parent`), even after a ``kill -9`` of it.  A process that fails or dies raises
    ``RuntimeError`` with its one-line message (the failed process's own, before the others' reports of
    it); the others are stopped."""

    ctx = mp.get_context("spawn")
    queue = ctx.SimpleQueue()
    port = _free_port()
    procs = [ctx.Process(target=_spawned, args=(r, world, port, fn, args, queue, os.getpid(), timeout_s),
                         name=f"murre-rank-{r}", daemon=True)
             for r in range(world)]
    for p in procs:
        p.start()
    results: dict[int, tuple] = {}
    peer: list[str] = []  # other ranks' reports of a failure: raised when the failed rank's own never comes
    try:
        while len(results) + len(peer) < world:
            alive = [p for p in procs if p.is_alive()]
            while not queue.empty():
                r, status, payload = queue.get()
                if status == "error":
                    raise RuntimeError(payload)
                if status == "peer":
                    peer.append(payload)
                else:
                    results[r] = (status, payload)
            if len(results) + len(peer) < world and not alive:
                if queue.empty():
                    if peer:
                        raise RuntimeError(peer[0])
                    dead = next(r for r in range(world) if r not in results)
                    raise RuntimeError(f"process {dead} died (exit code {procs[dead].exitcode})")
                continue
            for p in alive:
                p.join(timeout=0.05)
        if peer:
            raise RuntimeError(peer[0])
    finally:
        for p in procs:
            if p.is_alive() and len(results) < world:
                p.terminate()
            p.join()
    return [results[r][1] for r in range(world)]
