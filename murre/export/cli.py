"""The export's command line: ``WORK_DIR format=F [out=DIR] [key=value ...]``, the keys being
:class:`~murre.export.options.ExportOptions`' fields.  Values are data: a path is taken verbatim (no
interpolation, no quoting rules); numbers, ``true``/``false`` and ``null`` are read for the fields that take
them.  The ``--format F``-style flags of murre 0.1 still work for one release, with a one-line deprecation notice."""
from __future__ import annotations

import types
import typing
from dataclasses import fields
from pathlib import Path
from typing import Sequence

from murre.core.errors import ConfigError
from murre.core.schema import build_options
from murre.export.options import FORMATS, ExportOptions

__all__ = ["ExportCommand", "parse_command_line", "USAGE"]

USAGE = "python scripts/export.py WORK_DIR format=nerfstudio|colmap|depth [out=DIR] [images=copy|relative|link|none] [key=value ...]"
_COMMAND_KEYS = ("format", "out")


class ExportCommand(typing.NamedTuple):
    work_dir: Path
    format: str
    out: Path | None
    options: ExportOptions
    deprecated: tuple[str, ...]  # the old flags used (the caller prints one notice)


def _value(text: str, tp, key: str):
    """The command-line text of field ``key`` as the type its annotation ``tp`` wants (strings verbatim)."""
    args = typing.get_args(tp) if typing.get_origin(tp) in (typing.Union, types.UnionType) else (tp,)
    if type(None) in args and text.lower() in ("null", "none", "~"):
        return None
    kinds = [a for a in args if a is not type(None)]
    if str in kinds:
        return text
    if bool in kinds:
        if text.lower() in ("true", "false"):
            return text.lower() == "true"
        raise ConfigError(f"{key} must be true or false, got {text!r}")
    if int in kinds:
        try:
            return int(text)
        except ValueError:
            raise ConfigError(f"{key} must be an integer, got {text!r}") from None
    if float in kinds:
        try:
            return float(text)
        except ValueError:
            raise ConfigError(f"{key} must be a number, got {text!r}") from None
    return text


def parse_command_line(argv: Sequence[str]) -> ExportCommand:
    """``WORK_DIR key=value ...`` (and the deprecated ``--key value`` flags) -> :class:`ExportCommand`."""
    names = [f.name for f in fields(ExportOptions)]
    hints = typing.get_type_hints(ExportOptions)
    raw: dict[str, str] = {}
    positional: list[str] = []
    old: list[str] = []
    args = list(argv)
    i = 0
    while i < len(args):
        a = args[i]
        if a.startswith("--") and len(a) > 2:
            flag, eq, val = a[2:].partition("=")
            key = flag.replace("-", "_")
            if not eq:
                if i + 1 >= len(args):
                    raise ConfigError(f"--{flag} needs a value (usage: {USAGE})")
                i += 1
                val = args[i]
            old.append(f"--{flag}")
        elif "=" in a and a.partition("=")[0].isidentifier() and not Path(a).exists():
            key, _, val = a.partition("=")
        else:
            positional.append(a)
            i += 1
            continue
        if key not in names and key not in _COMMAND_KEYS:
            raise ConfigError(f"unknown option {key!r} (known: {', '.join((*_COMMAND_KEYS, *names))})")
        if key in raw:
            raise ConfigError(f"{key} given twice")
        raw[key] = val
        i += 1
    if len(positional) != 1:
        raise ConfigError(f"give one work folder (usage: {USAGE})" if not positional else
                          f"more than one work folder given: {' '.join(positional)} (options are key=value; usage: {USAGE})")
    fmt = raw.pop("format", None)
    if fmt is None:
        raise ConfigError(f"format= is required ({'|'.join(FORMATS)}; usage: {USAGE})")
    if fmt not in FORMATS:
        raise ConfigError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    out = raw.pop("out", None)
    values = {k: _value(v, hints[k], k) for k, v in raw.items()}
    opts = build_options(ExportOptions, values, "")
    return ExportCommand(Path(positional[0]), fmt, Path(out) if out else None, opts, tuple(old))
