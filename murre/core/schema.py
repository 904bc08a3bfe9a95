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

from murre.core.errors import ConfigError

__all__ = ["build_options", "to_plain"]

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
    if origin in (Union, types.UnionType):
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
    """Instantiate dataclass ``cls`` from a mapping, recursively; unknown keys and values of the wrong
    type raise ConfigError naming the key."""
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
        if is_dataclass(cur):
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
