"""The command-line tools' shared wrapper: ``scripts/*.py`` parse their arguments, call the package, and end
through :func:`run_main`::

    if __name__ == "__main__":
        run_main(main, "finished views are kept; rerun to resume")

which installs the signal handlers (:func:`murre.core.signals.cli`: SIGTERM/SIGHUP/Ctrl-C end with one line and
exit status ``128 + signal``), turns a :class:`~murre.core.errors.UsageError` into one ``error: ...`` line on
stderr and exit status 2, prints the script's docstring for ``-h`` / no arguments when it has no parser of
its own, and exits with ``main``'s return value.  :func:`run` is the same without the handlers and the exit
(tests call it in-process); :func:`usage_errors` is the UsageError rule for a Hydra app's task function,
whose exceptions Hydra would otherwise print as a traceback and exit 1.

The convention for arguments (README, "Command lines"): a script whose options have a schema takes Hydra
``key=value`` overrides of it; only scripts without one (benchmarks, importers, generators) take flags.
"""
from __future__ import annotations

import contextlib
import os
import re
import sys
from pathlib import Path
from typing import Callable, Iterator, NoReturn, Sequence

from murre.core import signals
from murre.core.errors import UsageError

__all__ = ["run_main", "run", "usage_errors", "error_line", "quote_override", "is_override", "deprecated",
           "skip_teardown"]

DEFAULT_HINT = "finished stages and views are kept; rerun to resume"
_OVERRIDE = re.compile(r"^(\+{0,2}|~)[A-Za-z_][\w.\-]*(@[\w.:/]+)?=|^~[A-Za-z_][\w.\-]*$")  # key=v, +key=v, ~key


def error_line(e: BaseException) -> str:
    """``error: <the first line of e>`` (the type's name when the message is empty)."""
    lines = str(e).strip().splitlines()
    return f"error: {lines[0] if lines else type(e).__name__}"


_TEARDOWN = {"skip": False}


def skip_teardown() -> None:
    """Ask :func:`run_main` to end this process with ``os._exit`` (streams flushed, the same exit status) instead
    of Python's finalisation.  Called by a launched rank once its process group is closed: a gloo worker thread
    may still release the last collective's tensors while the interpreter finalises, and that thread then
    aborts the process (SIGABRT, ``~AsyncAllgatherWork`` in ``ProcessGroupGloo::runLoop``) although every
    output was written.  Nothing is left to tear down by then: outputs are written atomically, the lock's
    file descriptor closes with the process."""
    _TEARDOWN["skip"] = True


def _wants_help(argv: Sequence[str]) -> bool:
    return not argv or argv[0] in ("-h", "--help")


def run(main: Callable[..., int | None], argv: Sequence[str] | None = None, *, doc: str | None = None,
        catch: tuple[type[BaseException], ...] = (UsageError,)) -> int:
    """``main(argv)`` (``main()`` when ``argv`` is None) -> its exit status: ``catch`` (UsageError) -> one line
    on stderr and 2.  With ``doc``, ``-h`` / ``--help`` / no arguments print it and return 0."""
    if doc is not None and _wants_help(sys.argv[1:] if argv is None else argv):
        print(doc)
        return 0
    try:
        code = main() if argv is None else main(list(argv))
    except catch as e:
        print(error_line(e), file=sys.stderr, flush=True)
        return 2
    return int(code or 0)


def run_main(main: Callable[..., int | None], resume_hint: str = DEFAULT_HINT, *, doc: str | None = None,
             catch: tuple[type[BaseException], ...] = (UsageError,)) -> NoReturn:
    """An entry point's whole ``__main__`` block: the signal handlers (``resume_hint`` ends the interrupt's line),
    :func:`run` on the command line, ``sys.exit`` with its status."""
    with signals.cli(resume_hint):
        code = run(main, doc=doc, catch=catch)
    if _TEARDOWN["skip"]:
        for f in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                f.flush()
        os._exit(code)
    sys.exit(code)


@contextlib.contextmanager
def usage_errors(catch: tuple[type[BaseException], ...] = (UsageError,)) -> Iterator[None]:
    """``with usage_errors(): ...`` inside a Hydra task function: a UsageError ends the process with one line and
    exit status 2 (``SystemExit`` passes through Hydra; an ``Exception`` would be printed as a traceback)."""
    try:
        yield
    except catch as e:
        print(error_line(e), file=sys.stderr, flush=True)
        raise SystemExit(2) from None


def quote_override(value: str) -> str:
    """A Hydra override value that keeps ``value`` (a path) verbatim: spaces, commas, quotes, ``=``, backslashes.

    In a quoted value Hydra reads ``\\'`` as a quote and ``\\\\`` as one backslash only before a quote (or the
    closing one); any other backslash is itself.  So quotes are escaped, and the backslashes just before a
    quote or the end are doubled."""
    s = re.sub(r"(\\*)'", lambda m: m.group(1) * 2 + "\\'", str(value))
    s = re.sub(r"(\\+)$", lambda m: m.group(1) * 2, s)
    return f"'{s}'"


def is_override(arg: str) -> bool:
    """Whether a command-line word is a Hydra override (``key=value``) rather than a path or a flag: it has the
    form ``key=...`` and is not an existing file or folder (a folder may have ``=`` in its name)."""
    return bool(_OVERRIDE.match(arg)) and not Path(arg).exists()


def deprecated(old: str, new: str, removal: str = "murre 0.2") -> str:
    """The one-line notice a deprecated spelling prints on stderr (it still works until ``removal``)."""
    return f"warning: {old} is deprecated and will be removed in {removal}; use {new}"
