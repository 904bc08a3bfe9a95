"""The one strict builder of every options schema: a dataclass instantiated from a mapping (a composed Hydra
config, a dict, JSON), recursively, with unknown keys and values of the wrong type refused in one line naming
the key (:class:`~murre.core.errors.ConfigError`).  Each options class's ``validate()`` checks ranges and
choices; this module checks names and types only."""
from __future__ import annotations

import json
import types
import typing
from dataclasses import asdict, fields, is_dataclass
from typing import Any, Mapping, Union

from murre.core.cli import quote_override
from murre.core.errors import ConfigError

__all__ = ["build_options", "to_plain", "verbatim", "verbatim_overrides", "schema_node"]

_TYPE_WORDS = {bool: "true or false", int: "an integer", float: "a number", str: "a string", list: "a list",
               dict: "a mapping", type(None): "null"}


def _type_words(tp) -> str:
    if typing.get_origin(tp) in (Union, types.UnionType):
        return " or ".join(_type_words(a) for a in typing.get_args(tp))
    return _TYPE_WORDS.get(typing.get_origin(tp) or tp, getattr(tp, "__name__", str(tp)))


def _coerce(value, tp, key: str):
    """``value`` checked against the field's annotation ``tp`` (ints are accepted for floats, tuples for
    lists); raises ConfigError naming the key.  This is the one place config *types* are checked; each
    options class's ``validate()`` checks ranges and choices."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if isinstance(tp, type) and is_dataclass(tp):
        if isinstance(value, Mapping):
            return build_options(tp, value, key)
        if is_dataclass(value) and isinstance(value, tp):
            return value
    elif origin in (Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key)
            except ConfigError:
                pass
    elif tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif tp is str:
        if isinstance(value, str):
            return value
    elif (origin or tp) is list:
        if isinstance(value, (list, tuple)):
            return list(value)
    elif (origin or tp) is dict:
        if isinstance(value, Mapping):
            return dict(value)
    else:
        return value
    raise ConfigError(f"{key} must be {_type_words(tp)}, got {value!r}")


def build_options(cls, data: Mapping | None, where: str):
    """Instantiate dataclass ``cls`` from a mapping, recursively (a field typed ``Options | None`` takes a
    mapping too); unknown keys and values of the wrong type raise ConfigError naming the key."""
    if data is not None and not isinstance(data, Mapping):
        raise ConfigError(f"{where or 'the config'} must be a mapping of options, got {data!r}")
    data = dict(data or {})
    names = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(f"unknown config key(s) {', '.join(f'{where}.{k}' if where else k for k in unknown)} "
                          f"(known: {', '.join(names)})")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    defaults = cls()
    for k, v in data.items():
        cur = getattr(defaults, k)
        key = f"{where}.{k}" if where else k
        if is_dataclass(cur) and not (v is None and type(None) in typing.get_args(hints.get(k))):
            kwargs[k] = build_options(type(cur), v, key)
        else:
            kwargs[k] = _coerce(v, hints.get(k, Any), key)
    return cls(**kwargs)


def to_plain(cfg) -> dict:
    if cfg is None:
        return {}
    try:
        from omegaconf import DictConfig, OmegaConf

        if isinstance(cfg, DictConfig):
            return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]
    except ImportError:  # pragma: no cover
        pass
    if is_dataclass(cfg):
        return asdict(cfg)
    return json.loads(json.dumps(dict(cfg), default=str))


def schema_node(cls) -> dict:
    """A dataclass's defaults as a plain mapping (what the ConfigStore holds for a group's ``default``)."""
    return asdict(cls())


# ------------------------------------------------------------------------------------------ paths are data
def verbatim(value: str) -> str:
    """A Hydra override value that composes to exactly ``value``: OmegaConf's interpolation escaped
    (``${`` -> ``\\${``), then quoted for Hydra's override parser (:func:`murre.core.cli.quote_override`), so a path such as
    ``sc${oc.env:X,}`` is a folder name, not an interpolation."""
    s = str(value)
    out = []
    i = 0
    while i < len(s):  # OmegaConf: n backslashes before "${" are literal when written 2n + 1 times
        if s[i] == "\\" or s.startswith("${", i):
            j = i
            while j < len(s) and s[j] == "\\":
                j += 1
            n = j - i
            if s.startswith("${", j):
                out.append("\\" * (2 * n + 1) + "${")
                i = j + 2
            else:
                out.append("\\" * n)
                i = j
        else:
            out.append(s[i])
            i += 1
    return quote_override("".join(out))


def _is_path_key(key: str, path_keys) -> bool:
    return any(key == k or (k.endswith(".") and key.startswith(k)) for k in path_keys)


def verbatim_overrides(overrides, path_keys) -> list[str]:
    """Command-line overrides with the values of path keys made verbatim (:func:`verbatim`): a path from the
    command line is data, never an interpolation.  ``path_keys``: dotted keys (``"work_dir"``,
    ``"model.checkpoint"``), or prefixes ending in ``.`` (``"paths."``: every key under it).  A value the
    user quoted for Hydra (``'a b'``, ``"a b"``) is unquoted first; ``key=null`` stays null (no path); other
    overrides pass unchanged."""
    out = []
    for o in overrides:
        o = str(o)
        if o.startswith("-") or "=" not in o:
            out.append(o)
            continue
        key, value = o.split("=", 1)
        if not _is_path_key(key.lstrip("+~"), path_keys) or key.startswith("~"):
            out.append(o)
            continue
        if value == "null":  # no path (a folder named so is ./null)
            out.append(o)
            continue
        if len(value) >= 2 and value[0] == value[-1] and value[0] in "'\"":
            value = _unquote(value)
        out.append(f"{key}={verbatim(value)}")
    return out


def _unquote(value: str) -> str:
    """The content of a Hydra quoted value (``\\'`` -> ``'``, backslashes before a quote halved)."""
    q, body = value[0], value[1:-1]
    out, i = [], 0
    while i < len(body):
        if body[i] == "\\":
            j = i
            while j < len(body) and body[j] == "\\":
                j += 1
            n = j - i
            if j < len(body) and body[j] == q:
                out.append("\\" * (n // 2) + (q if n % 2 else ""))
                i = j + (1 if n % 2 else 0)
            elif j == len(body):
                out.append("\\" * (n // 2))
                i = j
            else:
                out.append("\\" * n)
                i = j
        else:
            out.append(body[i])
            i += 1
    return "".join(out)
