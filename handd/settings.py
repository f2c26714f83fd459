"""Frozen settings dataclasses built from YAML mappings, validated as they are built.

A stage declares its settings as a frozen dataclass whose fields use `setting` (a default, a one-line doc
with the unit, and an optional range). `build` turns a mapping into that dataclass, recursing into nested
dataclasses and tuples of them, and raises `ConfigError` naming the key path, the bad value and what is
allowed: ``actuator.channels[2].v_max: 40.0 is above the maximum 15.8``. Unknown keys are refused.
A dataclass may define ``check(self, key_path)`` for rules that span fields.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from typing import Any, Literal, TypeVar, Union, get_args, get_origin

from handd.errors import ConfigError

T = TypeVar("T")


def setting(
    default: Any = dataclasses.MISSING,
    doc: str = "",
    *,
    min: float | None = None,
    max: float | None = None,
    default_factory: Any = dataclasses.MISSING,
) -> Any:
    """A settings field: default, doc (with the unit) and an optional inclusive range."""
    metadata = {"doc": doc, "min": min, "max": max}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def build(cls: type[T], data: Any, key_path: str = "") -> T:
    """``cls`` from ``data`` (a mapping, or None for all defaults), validated; errors name ``key_path``."""
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(key_path or "(top level)", f"must be a mapping, got {_show(data)}", data)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for key in data:
        if key not in fields:
            raise ConfigError(
                _join(key_path, str(key)), f"unknown key; allowed here: {', '.join(sorted(fields))}", key
            )
    hints = typing.get_type_hints(cls)
    values: dict[str, Any] = {}
    for name, f in fields.items():
        path = _join(key_path, name)
        if name in data:
            values[name] = _convert(hints[name], data[name], path, f.metadata)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(path, "is required")
    try:
        obj = cls(**values)
    except (TypeError, ValueError) as error:
        raise ConfigError(key_path or "(top level)", str(error)) from error
    check = getattr(obj, "check", None)
    if callable(check):
        check(key_path)
    return obj


def _join(base: str, key: str) -> str:
    return f"{base}.{key}" if base else key


def _show(value: Any) -> str:
    return f"{value!r} ({type(value).__name__})"


def _convert(hint: Any, value: Any, path: str, metadata: Mapping[str, Any]) -> Any:
    origin = get_origin(hint)
    args = get_args(hint)
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return _convert(inner[0], value, path, metadata)
        errors = []
        for option in inner:
            try:
                return _convert(option, value, path, metadata)
            except ConfigError as error:
                errors.append(str(error))
        raise ConfigError(path, f"{_show(value)} fits none of {inner}", value)
    if origin is Literal:
        if value not in args:
            raise ConfigError(path, f"{_show(value)} is not one of {', '.join(map(repr, args))}", value)
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(path, f"must be a list, got {_show(value)}", value)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{path}[{i}]", metadata) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(path, f"must have {len(args)} items, got {len(value)}", value)
        pairs = enumerate(zip(args, value, strict=True))
        return tuple(_convert(a, v, f"{path}[{i}]", metadata) for i, (a, v) in pairs)
    if origin in (dict, Mapping):
        if not isinstance(value, Mapping):
            raise ConfigError(path, f"must be a mapping, got {_show(value)}", value)
        key_type, value_type = args
        return types.MappingProxyType(
            {
                _convert(key_type, k, path, {}): _convert(value_type, v, f"{path}.{k}", metadata)
                for k, v in value.items()
            }
        )
    if dataclasses.is_dataclass(hint):
        return build(hint, value, path)  # type: ignore[arg-type]
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(path, f"must be true or false, got {_show(value)}", value)
        return value
    if hint in (int, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(path, f"must be a number, got {_show(value)}", value)
        if hint is int and not float(value).is_integer():
            raise ConfigError(path, f"must be a whole number, got {_show(value)}", value)
        number = hint(value)
        if number != number or number in (float("inf"), float("-inf")):
            raise ConfigError(path, f"must be finite, got {value!r}", value)
        low, high = metadata.get("min"), metadata.get("max")
        if low is not None and number < low:
            raise ConfigError(path, f"{value!r} is below the minimum {low}", value)
        if high is not None and number > high:
            raise ConfigError(path, f"{value!r} is above the maximum {high}", value)
        return number
    if hint is str:
        if isinstance(value, bool):
            # YAML 1.1 reads a bare on/off/yes/no as a boolean: the words `on` and `off` need quotes.
            raise ConfigError(
                path,
                f"must be a string, got {_show(value)}; YAML reads a bare on/off/yes/no as true/false, "
                "so quote the word ('off')",
                value,
            )
        if not isinstance(value, str):
            raise ConfigError(path, f"must be a string, got {_show(value)}", value)
        return value
    if hint is Any:
        return value
    raise ConfigError(path, f"cannot read a value of type {hint}")


def describe(cls: type[Any], indent: int = 0) -> list[str]:
    """One line per field (name, default, doc), for documentation and `handd config --help`."""
    lines = []
    for f in dataclasses.fields(cls):
        doc = f.metadata.get("doc", "")
        default = f.default if f.default is not dataclasses.MISSING else "..."
        lines.append(f"{'  ' * indent}{f.name}: {default!r}  # {doc}")
    return lines
