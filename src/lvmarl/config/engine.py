"""Typed, validated configurations built from ``key=value`` strings or a YAML file.

A config is a frozen dataclass. Each field's metadata may carry a check: ``choices`` (a callable
returning the valid values, so registries stay the source of truth), ``min`` (inclusive),
``gt`` (exclusive lower bound), ``max`` (inclusive). Every error is a ``ConfigError`` whose
message names the key, the bad value and what is valid.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Literal

import yaml


class ConfigError(ValueError):
    """A bad configuration key or value; the message is one line meant for the user."""


def _choices(field: dataclasses.Field) -> tuple[Any, ...] | None:
    choices = field.metadata.get("choices")
    if callable(choices):
        choices = choices()
    return tuple(choices) if choices is not None else None


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls) if dataclasses.is_dataclass(cls) else {}


def _parse_scalar(key: str, text: str, kind: type) -> Any:
    if kind is bool:
        lowered = text.strip().lower()
        if lowered in ("true", "1", "yes", "on"):
            return True
        if lowered in ("false", "0", "no", "off"):
            return False
        raise ConfigError(f"{key} must be true or false, got {text!r}")
    if kind is int:
        try:
            value = float(text)
        except ValueError:
            raise ConfigError(f"{key} must be an integer, got {text!r}") from None
        if not value.is_integer():
            raise ConfigError(f"{key} must be an integer, got {text!r}")
        return int(value)
    if kind is float:
        try:
            return float(text)
        except ValueError:
            raise ConfigError(f"{key} must be a number, got {text!r}") from None
    return text


def _coerce(key: str, raw: Any, hint: Any) -> Any:
    """Convert a string (command line) or a YAML value to the field's declared type."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        members = [a for a in args if a is not type(None)]
        if raw is None or (isinstance(raw, str) and raw.strip().lower() in ("none", "null", "")):
            if type(None) in args:
                return None
        return _coerce(key, raw, members[0])
    if origin is Literal:
        value = str(raw)
        if value not in args:
            raise ConfigError(f"unknown {key} {value!r}; valid choices: {', '.join(args)}")
        return value
    if origin is tuple:
        element = args[0]
        if isinstance(raw, str):
            items = [item for item in raw.replace("(", "").replace(")", "").split(",") if item]
        elif isinstance(raw, Iterable):
            items = list(raw)
        else:
            items = [raw]
        if not items:
            raise ConfigError(f"{key} must be a non-empty comma-separated list")
        return tuple(_coerce(key, item, element) for item in items)
    if isinstance(raw, str):
        return _parse_scalar(key, raw, hint)
    if isinstance(raw, bool) and hint is not bool:
        raise ConfigError(f"{key} must be {getattr(hint, '__name__', hint)}, got {raw!r}")
    if hint is float and isinstance(raw, int | float) and not isinstance(raw, bool):
        return float(raw)
    if hint is int and isinstance(raw, float) and raw.is_integer():
        return int(raw)
    if hint in (int, float, bool, str) and not isinstance(raw, hint):
        return _parse_scalar(key, str(raw), hint)
    return raw


def _check(field: dataclasses.Field, value: Any) -> None:
    key = field.name
    meta = field.metadata
    choices = _choices(field)
    if choices is not None and value not in choices:
        raise ConfigError(f"unknown {key} {value!r}; valid choices: {', '.join(map(str, choices))}")
    values = value if isinstance(value, tuple) else (value,)
    for item in values:
        if item is None or isinstance(item, bool | str):
            continue
        if isinstance(item, float) and not math.isfinite(item):
            raise ConfigError(f"{key} must be a finite number, got {item}")
        if "gt" in meta and not item > meta["gt"]:
            raise ConfigError(f"{key} must be > {meta['gt']}, got {item}")
        if "min" in meta and not item >= meta["min"]:
            raise ConfigError(f"{key} must be >= {meta['min']}, got {item}")
        if "max" in meta and not item <= meta["max"]:
            raise ConfigError(f"{key} must be <= {meta['max']}, got {item}")


def parse_assignments(argv: Iterable[str]) -> dict[str, str]:
    """``["a=1", "b=x"]`` -> ``{"a": "1", "b": "x"}``; a token without ``=`` is an error."""
    pairs: dict[str, str] = {}
    for token in argv:
        key, sep, value = token.partition("=")
        if not sep or not key:
            raise ConfigError(f"expected key=value, got {token!r}")
        if key in pairs:
            raise ConfigError(f"key {key!r} given twice")
        pairs[key] = value
    return pairs


T = typing.TypeVar("T")


def build(cls: type[T], values: Mapping[str, Any], ignore: Iterable[str] = ()) -> T:
    """Construct and validate ``cls`` from ``values`` (strings or typed values).

    Unknown keys raise ``ConfigError`` listing the valid ones; ``ignore`` names keys that the
    caller consumes itself (for instance ``config``). A class with a ``presets(values)``
    classmethod gets the values it returns for every key that ``values`` does not give.
    """
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = _field_types(cls)
    ignored = set(ignore)
    presets = getattr(cls, "presets", None)
    if callable(presets):
        values = {**presets(values), **values}
    kwargs = {}
    for key, raw in values.items():
        if key in ignored:
            continue
        if key not in fields:
            raise ConfigError(f"unknown key {key!r}; valid keys: {', '.join(sorted(fields))}")
        kwargs[key] = _coerce(key, raw, hints[key])
    instance = cls(**kwargs)
    for field in dataclasses.fields(cls):
        _check(field, getattr(instance, field.name))
    validate = getattr(instance, "validate", None)
    if callable(validate):
        try:
            validate()
        except ConfigError:
            raise
        except ValueError as error:
            raise ConfigError(str(error)) from None
    return instance


def to_dict(config: Any) -> dict[str, Any]:
    """A plain, YAML-ready dict (tuples become lists)."""
    out = {}
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        out[field.name] = list(value) if isinstance(value, tuple) else value
    return out


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a config YAML written by ``save_yaml``; a missing or malformed file is a ConfigError."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        first_line = str(error).splitlines()[0] if str(error) else "invalid YAML"
        raise ConfigError(f"config file {str(path)!r} is not valid YAML: {first_line}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {str(path)!r} must hold a mapping of key: value")
    return data


def save_yaml(config: Any, path: str | Path) -> None:
    Path(path).write_text(yaml.safe_dump(to_dict(config), sort_keys=False))


def field(default: Any, help: str, **checks: Any) -> Any:
    """A dataclass field with a help string and checks (``choices``, ``min``, ``gt``, ``max``)."""
    return dataclasses.field(default=default, metadata={"help": help, **checks})


def describe(cls: type) -> list[tuple[str, str, str]]:
    """(key, default, help) for every field, for ``lvmarl <command> help``."""
    rows = []
    for f in dataclasses.fields(cls):
        rows.append((f.name, repr(f.default), f.metadata.get("help", "")))
    return rows


def coerce(cls: type, key: str, raw: Any) -> Any:
    """``raw`` (a string as on the command line, or a YAML value) as the field ``key`` of
    ``cls`` holds it, unchecked: ``coerce(TrainConfig, "lr_decay", "on")`` -> ``True``."""
    return _coerce(key, raw, _field_types(cls)[key])
