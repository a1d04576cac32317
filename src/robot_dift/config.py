"""Typed, frozen configuration dataclasses that read and write themselves as JSON.

Every component's config (`FPNConfig`, `HeadConfig`, `DistillConfig`, an encoder's config, the
training job's `TrainConfig` ...) is a frozen dataclass mixing in `Config`:

    cfg.to_dict()                      # plain JSON types; nested configs as dicts, tuples as lists
    FPNConfig.from_dict(data)          # the inverse; an unknown key raises, naming it
    cfg.replace(width=64)              # a changed copy (validated again by __post_init__)
    save_config(cfg, "run/train_config.json"); load_config(TrainConfig, "run/train_config.json")

A field typed with a config class is rebuilt from its dict; a config class may override
`from_dict` to pick a subclass (the encoder configs do, by their `name`). Presets are resolved
into complete configs once, at the top (`robot_dift.presets`); components only ever see configs.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import os
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from robot_dift.io_utils import write_json_atomic

C = TypeVar("C", bound="Config")


def _hints(cls: type) -> dict[str, Any]:
    cache = cls.__dict__.get("_type_hints_cache")
    if cache is None:
        cache = typing.get_type_hints(cls)
        cls._type_hints_cache = cache
    return cache


def _is_config_class(tp: Any) -> bool:
    return isinstance(tp, type) and issubclass(tp, Config)


def _convert(tp: Any, value: Any, where: str) -> Any:
    """Rebuild `value` (plain JSON) as type `tp`: nested configs, tuples, optionals."""
    if value is None:
        return None
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(tp):
            if arg is type(None):
                continue
            if _is_config_class(arg) and isinstance(value, Mapping):
                return arg.from_dict(value)
            if typing.get_origin(arg) is tuple and isinstance(value, (list, tuple)):
                return _convert(arg, value, where)
        return value
    if _is_config_class(tp):
        if isinstance(tp, type) and isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise TypeError(f"{where}: expected a mapping for {tp.__name__}, got {type(value).__name__}")
        return tp.from_dict(value)
    if origin is tuple and isinstance(value, (list, tuple)):
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, where) for v in value)
        return tuple(value)
    if origin is dict and isinstance(value, Mapping):
        return dict(value)
    return value


def _plain(value: Any) -> Any:
    if isinstance(value, Config):
        return value.to_dict()
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, Path):
        return str(value)
    return value


class Config:
    """Mixin for frozen config dataclasses: `to_dict`, `from_dict`, `replace`."""

    def to_dict(self) -> dict[str, Any]:
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self) if f.init}

    @classmethod
    def from_dict(cls: type[C], data: Mapping[str, Any]) -> C:
        if not isinstance(data, Mapping):
            raise TypeError(f"{cls.__name__}.from_dict needs a mapping, got {type(data).__name__}")
        names = [f.name for f in dataclasses.fields(cls) if f.init]
        unknown = [k for k in data if k not in names]
        if unknown:
            hints = {k: difflib.get_close_matches(k, names, n=1) for k in unknown}
            detail = ", ".join(
                f"{k!r}" + (f" (did you mean {h[0]!r}?)" if h else "") for k, h in hints.items()
            )
            raise ValueError(f"unknown {cls.__name__} keys {detail}; allowed: {', '.join(names)}")
        hints = _hints(cls)
        kwargs = {k: _convert(hints.get(k, Any), v, f"{cls.__name__}.{k}") for k, v in data.items()}
        return cls(**kwargs)

    def replace(self: C, **changes: Any) -> C:
        return dataclasses.replace(self, **changes)


def set_frozen(obj: Any, name: str, value: Any) -> None:
    """Normalise a field inside a frozen dataclass's __post_init__ (e.g. list -> tuple)."""
    object.__setattr__(obj, name, value)


def save_config(config: Config, path: str | os.PathLike) -> None:
    """Write a config as JSON, atomically (fsynced)."""
    write_json_atomic(path, {"config_class": type(config).__name__, **config.to_dict()})


def load_config(cls: type[C], path: str | os.PathLike) -> C:
    """Read a config written by `save_config` (or a plain dict of its fields)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file {str(path)!r} does not exist")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a config file holds a JSON object, got {type(data).__name__}")
    kind = data.pop("config_class", cls.__name__)
    if kind != cls.__name__:
        raise ValueError(f"{path} holds a {kind}, not a {cls.__name__}")
    try:
        return cls.from_dict(data)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: {err}") from None


def apply_overrides(config: C, overrides: Mapping[str, Any]) -> C:
    """A copy of `config` with dotted-path fields replaced: {"optim.lr": 1e-3, "run.steps": 10}.

    Values are converted as `from_dict` would (lists to tuples, dicts to nested configs); an
    unknown path raises, naming it and the fields that exist there."""
    nested: dict[str, dict[str, Any]] = {}
    direct: dict[str, Any] = {}
    for path, value in overrides.items():
        head, _, rest = path.partition(".")
        (nested.setdefault(head, {}).__setitem__(rest, value) if rest else direct.__setitem__(head, value))
    names = {f.name for f in dataclasses.fields(config) if f.init}
    for head in [*direct, *nested]:
        if head not in names:
            hint = difflib.get_close_matches(head, names, n=1)
            raise ValueError(
                f"{type(config).__name__} has no field {head!r}"
                + (f" (did you mean {hint[0]!r}?)" if hint else "")
                + f"; fields: {', '.join(sorted(names))}"
            )
    hints = _hints(type(config))
    changes = {k: _convert(hints.get(k, Any), v, f"{type(config).__name__}.{k}") for k, v in direct.items()}
    for head, sub in nested.items():
        inner = changes.get(head, getattr(config, head))
        if not isinstance(inner, Config):
            raise ValueError(
                f"{type(config).__name__}.{head} is {inner!r}; cannot set {', '.join(sub)} inside it"
            )
        changes[head] = apply_overrides(inner, sub)
    return config.replace(**changes) if changes else config
