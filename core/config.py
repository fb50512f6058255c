"""Typed configuration: dataclasses filled from TOML, with unknown keys rejected.

Every config is a (frozen) dataclass with a docstring per field. :func:`from_mapping` builds one
from a nested dict; a typo in a key, a wrong type or a missing required value raises
:class:`~pdlor.errors.ConfigError` naming the dotted path, instead of being silently ignored.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from pdlor.errors import ConfigError

T = TypeVar("T")


def _convert(tp: Any, value: Any, path: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a table, got {type(value).__name__}")
        return from_mapping(tp, value, path)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(a, value, path)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError("; ".join(errors))
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(f"{path}: {value!r} is not one of {typing.get_args(tp)}")
        return value
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a table, got {type(value).__name__} {value!r}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {type(value).__name__}")
        args = typing.get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{path}: expected {len(args)} values, got {len(value)}")
            return tuple(_convert(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
        elem = args[0] if args else Any
        out = [_convert(elem, v, f"{path}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        if value != value:
            raise ConfigError(f"{path}: nan is not a setting (TOML allows it; no pdlor setting does)")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    return value


def from_mapping(cls: type[T], data: dict[str, Any], path: str = "") -> T:
    """Build dataclass ``cls`` from ``data``; unknown keys and bad types raise ConfigError."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls} is not a dataclass")
    if not isinstance(data, dict):
        raise ConfigError(f"{path or cls.__name__}: expected a table, got {type(data).__name__} {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = path or cls.__name__
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known: {sorted(fields)}")
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _convert(hints[name], value, f"{path}.{name}" if path else name)
    try:
        return cls(**kwargs)
    except TypeError as e:
        raise ConfigError(f"{path or cls.__name__}: {e}") from e
    except ValueError as e:
        raise ConfigError(f"{path or cls.__name__}: {e}") from e


def read_toml(file: str | Path) -> dict[str, Any]:
    """The parsed TOML file; ConfigError if it cannot be read, is not UTF-8 or not TOML."""
    try:
        with open(file, "rb") as f:
            return tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"cannot read config {file}: {e}") from e


def load_toml(cls: type[T], file: str | Path, section: str | None = None, required: bool = True) -> T:
    """Load ``cls`` from a TOML file (optionally one top-level table of it). A missing
    ``section`` is an error (a misspelled table name would otherwise load the defaults in
    silence), unless ``required`` is False: then the defaults."""
    data = read_toml(file)
    if section is not None:
        if section not in data:
            if required:
                raise ConfigError(f"{file}: no [{section}] table; its tables: {sorted(data)}")
            return from_mapping(cls, {}, section)
        data = data[section]
    return from_mapping(cls, data, section or "")


def check_finite_fields(obj: Any) -> None:
    """ConfigError naming the first float of dataclass ``obj`` (a field, or an element of a
    tuple field, nested tuples included) that is NaN or infinite. Nested dataclasses are left to
    their own checks. For configs whose every number must be finite: one call covers the
    fields a per-field check would forget."""

    def walk(v: Any, path: str) -> None:
        if isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(f"{path} must be finite, got {v!r}")
        if isinstance(v, (tuple, list)):
            for i, x in enumerate(v):
                walk(x, f"{path}[{i}]")

    for f in dataclasses.fields(obj):
        walk(getattr(obj, f.name), f.name)


def check_ranges(obj: Any, ranges: dict[str, tuple[float, float]]) -> None:
    """ConfigError for the first field of ``obj`` named in ``ranges`` (a number, or a tuple of
    numbers: every element) outside its ``[lo, hi]``."""
    for name, (lo, hi) in ranges.items():
        v = getattr(obj, name)
        for x in (v if isinstance(v, (tuple, list)) else (v,)):
            if not (isinstance(x, (int, float)) and not isinstance(x, bool) and lo <= x <= hi):
                raise ConfigError(f"{name} must be in [{lo:g}, {hi:g}], got {v!r}")

