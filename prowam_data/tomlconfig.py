"""TOML tables -> config dataclasses, checked against the dataclass's type hints.

Every config file of prowam (mappings, label configs) goes through here, so unknown
keys and wrong types get the same one-line message naming the file, the table, the
key and the value.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from pathlib import Path
from typing import Any


def _at(path: Path | None) -> str:
    """The message prefix naming the file ("" for a config that is not read from one)."""
    return f"{path}: " if path is not None else ""


def check_keys(error: type[Exception], path: Path | None, where: str, table: dict[str, Any], allowed: set[str]) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise error(
            f"{_at(path)}unknown key{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} in [{where}] "
            f"(allowed: {', '.join(sorted(allowed))})"
        )


def read_toml(path: Path, error: type[Exception], tables: set[str]) -> dict[str, Any]:
    """A TOML file whose top level may hold only ``tables``; unreadable or invalid files raise ``error``."""
    try:
        table = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as err:
        raise error(f"{path}: cannot read config ({err.strerror or err})") from err
    except tomllib.TOMLDecodeError as err:
        raise error(f"{path}: not valid TOML ({err})") from err
    check_keys(error, Path(path), "top level", table, tables)
    return table


def _describe(kind: Any) -> str:
    if kind is float:
        return "int or float"
    if isinstance(kind, type):
        return kind.__name__
    origin = typing.get_origin(kind)
    args = typing.get_args(kind)
    if origin is list:
        return f"a list of {_describe(args[0])}"
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_describe(args[0])}"
        return f"a list of {len(args)} {_describe(args[0])}"
    if origin in (types.UnionType, typing.Union):
        return " or ".join(_describe(a) for a in args if a is not type(None))
    return str(kind)


def _convert(kind: Any, value: Any) -> Any:
    """``value`` as ``kind``, or raise TypeError."""
    if kind is Any:
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise TypeError
        return float(value)
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError
        return value
    if kind in (str, bool):
        if not isinstance(value, kind):
            raise TypeError
        return value
    origin = typing.get_origin(kind)
    args = typing.get_args(kind)
    if origin in (types.UnionType, typing.Union):
        if value is None and type(None) in args:  # JSON null (TOML has none)
            return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(arg, value)
            except TypeError:
                continue
        raise TypeError
    if origin is tuple:
        if not isinstance(value, list):
            raise TypeError
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v) for v in value)
        if len(value) != len(args):
            raise TypeError
        return tuple(_convert(a, v) for a, v in zip(args, value, strict=True))
    if origin is list:
        if not isinstance(value, list):
            raise TypeError
        return [_convert(args[0], v) for v in value]
    if origin is dict:
        if not isinstance(value, dict):
            raise TypeError
        return dict(value)
    raise TypeError


def _nested_config(kind: Any) -> type | None:
    """The config dataclass of a field typed ``Config`` or ``Config | None``; None for any other type."""
    if dataclasses.is_dataclass(kind) and isinstance(kind, type):
        return kind
    if typing.get_origin(kind) in (types.UnionType, typing.Union):
        inner = [a for a in typing.get_args(kind) if a is not type(None)]
        if len(inner) == 1 and dataclasses.is_dataclass(inner[0]) and isinstance(inner[0], type):
            return inner[0]
    return None


def dataclass_from(
    cls: type, table: dict[str, Any], where: str, path: Path | None, error: type[Exception], **fixed: Any
) -> Any:
    """Build ``cls`` from a TOML table; ``fixed`` fields are given, not read. A field whose type is
    itself a config dataclass is read from the sub-table ``[where.field]``."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    check_keys(error, path, where, table, names - set(fixed))
    kwargs: dict[str, Any] = dict(fixed)
    for name in sorted(names - set(fixed)):
        if name not in table:
            continue
        kind, value = hints[name], table[name]
        nested = _nested_config(kind)
        if nested is not None and isinstance(value, dict):
            kwargs[name] = dataclass_from(nested, value, f"{where}.{name}", path, error)
            continue
        try:
            kwargs[name] = _convert(kind, value)
        except TypeError:
            raise error(f"{_at(path)}[{where}] {name} = {value!r} should be {_describe(kind)}") from None
    try:
        return cls(**kwargs)
    except ValueError as err:  # __post_init__ validation
        raise error(f"{_at(path)}[{where}] {err}") from err


def to_table(config: Any) -> dict[str, Any]:
    """A config dataclass as plain values (nested configs as tables, tuples as lists), for JSON and TOML."""

    def plain(value: Any) -> Any:
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, tuple | list):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return value

    return plain(config)


def from_table[T](cls: type[T], table: dict[str, Any], defaults: dict[str, Any] | None = None) -> T:
    """Inverse of ``to_table`` (a run's saved config): unknown keys and wrong types raise ValueError
    naming the class and the key. ``defaults`` fill keys that configs saved before a field existed lack."""
    return dataclass_from(cls, {**(defaults or {}), **table}, cls.__name__, None, ValueError)


def typed(error: type[Exception], path: Path | None, where: str, key: str, value: Any, kind: Any) -> Any:
    """One TOML value as ``kind`` (float accepts ints), or ``error`` naming file, table and key."""
    try:
        return _convert(kind, value)
    except TypeError:
        raise error(f"{_at(path)}[{where}] {key} = {value!r} should be {_describe(kind)}") from None
