"""TOML tables -> config dataclasses, checked against the dataclass's type hints.

Every config file of prowam (mappings, label configs) goes through here, so unknown
keys and wrong types get the same one-line message naming the file, the table, the
key and the value.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any


def check_keys(error: type[Exception], path: Path, where: str, table: dict[str, Any], allowed: set[str]) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise error(
            f"{path}: unknown key{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} in [{where}] "
            f"(allowed: {', '.join(sorted(allowed))})"
        )


def _describe(kind: Any) -> str:
    if kind is float:
        return "int or float"
    if isinstance(kind, type):
        return kind.__name__
    origin = typing.get_origin(kind)
    args = typing.get_args(kind)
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
    if origin is dict:
        if not isinstance(value, dict):
            raise TypeError
        return dict(value)
    raise TypeError


def dataclass_from(
    cls: type, table: dict[str, Any], where: str, path: Path, error: type[Exception], **fixed: Any
) -> Any:
    """Build ``cls`` from a TOML table; ``fixed`` fields are given, not read."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    check_keys(error, path, where, table, names - set(fixed))
    kwargs: dict[str, Any] = dict(fixed)
    for name in sorted(names - set(fixed)):
        if name not in table:
            continue
        try:
            kwargs[name] = _convert(hints[name], table[name])
        except TypeError:
            raise error(f"{path}: [{where}] {name} = {table[name]!r} should be {_describe(hints[name])}") from None
    try:
        return cls(**kwargs)
    except ValueError as err:  # __post_init__ validation
        raise error(f"{path}: [{where}] {err}") from err


def typed(error: type[Exception], path: Path, where: str, key: str, value: Any, kind: Any) -> Any:
    """One TOML value as ``kind`` (float accepts ints), or ``error`` naming file, table and key."""
    try:
        return _convert(kind, value)
    except TypeError:
        raise error(f"{path}: [{where}] {key} = {value!r} should be {_describe(kind)}") from None
