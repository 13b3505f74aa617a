"""Strict, typed JSON round-trips for the project's config dataclasses (one implementation for all).

`config_from_dict(cls, data, where)` rebuilds a (possibly nested) dataclass from a dictionary:
- an unknown key is an error naming the closest valid key; a missing required field is an error;
- every value is checked against its field's annotation: `int` (not bool), `float` (an int is
  converted), `bool`, `str`, `None`, `Literal[...]`, unions of these, `tuple[X, ...]` /
  `tuple[X, Y]` and `list[X]` (from JSON lists), `dict` / `dict[K, V]` and nested dataclasses;
  other annotations are taken as given;
- the dataclass's own `__post_init__` checks (enums, ranges) run last.
Every failure is one `ConfigError` whose message starts with `where` (a file path or a class
name) and names the field, e.g. `run/config.json: fusion.hidden_size: expected an integer, got
'two hundred'`.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import json
import os
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from adageovln.errors import ConfigError

T = TypeVar("T")


def config_from_dict(cls: type[T], data: Any, where: str | None = None) -> T:
    """Build dataclass `cls` from `data`, checking every value against its field's annotation."""
    return _build(cls, data, where or cls.__name__, "")


def _build(cls: type[T], data: Any, where: str, prefix: str) -> T:
    if not isinstance(data, dict):
        place = f"{where}: {prefix[:-1]}" if prefix else where
        raise ConfigError(f"{place}: expected a JSON object of {cls.__name__} fields, got {_describe(data)}")
    hints = _type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in fields:
            raise closest_key_error(f"{where}: {prefix}{key}" if prefix else where, key, fields)
        kwargs[key] = _check(hints[key], value, where, f"{prefix}{key}")
    missing = [name for name, f in fields.items() if name not in kwargs
               and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if missing:
        raise ConfigError(f"{where}: {prefix}{cls.__name__} needs the field(s) {missing}")
    try:
        return cls(**kwargs)
    except (ValueError, KeyError) as exc:  # the dataclass's own checks (ranges, names)
        text = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
        raise ConfigError(f"{where}: {text}") from exc


@functools.cache
def _type_hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _check(hint: Any, value: Any, where: str, name: str) -> Any:
    """`value` converted to `hint` (ints to float, lists to tuples), or a ConfigError."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        errors = []
        for option in options:
            try:
                return _check(option, value, where, name)
            except ConfigError as exc:
                errors.append(exc)
        if len(options) == 1 and options[0] not in _NAMES:  # a container or dataclass: its own, deeper error
            raise errors[0]
        raise ConfigError(f"{where}: {name}: expected {_expected(hint)}, got {_describe(value)}")
    if dataclasses.is_dataclass(hint):
        return _build(hint, value, where, f"{name}.")
    if origin is typing.Literal:
        if value in args:
            return value
        raise ConfigError(f"{where}: {name}: expected one of {list(args)}, got {_describe(value)}")
    if hint is bool:
        return _require(isinstance(value, bool), hint, value, where, name)
    if hint is int:
        return _require(isinstance(value, int) and not isinstance(value, bool), hint, value, where, name)
    if hint is float:
        return float(_require(isinstance(value, (int, float)) and not isinstance(value, bool), hint, value, where, name))
    if hint is str:
        return _require(isinstance(value, str), hint, value, where, name)
    if hint is type(None):
        return _require(value is None, hint, value, where, name)
    if hint in (tuple, list) or origin in (tuple, list):
        _require(isinstance(value, (list, tuple)), hint, value, where, name)
        kind = origin or hint
        if not args:
            items = list(value)
        elif kind is list or args[-1] is Ellipsis:
            items = [_check(args[0], v, where, f"{name}[{i}]") for i, v in enumerate(value)]
        elif len(args) != len(value):
            raise ConfigError(f"{where}: {name}: expected a list of {len(args)} values, got {len(value)}")
        else:
            items = [_check(a, v, where, f"{name}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True))]
        return items if kind is list else tuple(items)
    if hint is dict or origin is dict:
        _require(isinstance(value, dict), hint, value, where, name)
        if len(args) == 2:
            return {k: _check(args[1], v, where, f"{name}.{k}") for k, v in value.items()}
        return value
    return value


def _require(ok: bool, hint: Any, value: Any, where: str, name: str) -> Any:
    if not ok:
        raise ConfigError(f"{where}: {name}: expected {_expected(hint)}, got {_describe(value)}")
    return value


_NAMES = {bool: "true or false", int: "an integer", float: "a number", str: "a string", type(None): "null",
          dict: "an object", list: "a list", tuple: "a list"}


def _expected(hint: Any) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_expected(a) for a in args)
    if origin in (tuple, list):
        return "a list"
    if origin is dict:
        return "an object"
    return _NAMES.get(hint, getattr(hint, "__name__", str(hint)))


def _describe(value: Any) -> str:
    kind = {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list",
            tuple: "a list", dict: "an object", type(None): "null"}.get(type(value), type(value).__name__)
    shown = repr(value) if len(repr(value)) <= 60 else repr(value)[:57] + "..."
    return f"{shown} ({kind})" if not isinstance(value, (dict, list, tuple)) else kind


def closest_key_error(where: str, key: str, valid, what: str = "key") -> ConfigError:
    """The error for an unknown key or name (`what` it is), naming the closest valid one."""
    valid = list(valid)
    close = difflib.get_close_matches(key, valid, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else f" (valid: {sorted(valid)})"
    return ConfigError(f"{where}: unknown {what} {key!r}{hint}")


def preset_lookup(table: Mapping[str, T], name: str, what: str, otherwise: str = "") -> T:
    """`table[name]`, or a KeyError `unknown {what} 'x'; choose one of [...]{otherwise}. Did you
    mean 'y'?` naming the closest preset (the one lookup of every preset table)."""
    if name in table:
        return table[name]
    close = difflib.get_close_matches(name, table, n=1)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    raise KeyError(f"unknown {what} {name!r}; choose one of {sorted(table)}{otherwise}.{hint}")


def save_config(config: Any, path: str | Path) -> None:
    """Write `config` as JSON atomically (a temporary file renamed into place), so that a process
    reading it meanwhile never sees half a file."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.tmp.{os.getpid()}")
    tmp.write_text(json.dumps(dataclasses.asdict(config), indent=2) + "\n")
    tmp.replace(path)


def read_json(path: str | Path, what: str, error: type[Exception] = ConfigError) -> Any:
    """The parsed JSON file at `path` (`what` it should hold, for the message); a missing or
    unreadable file, or invalid JSON, is one `error` naming the file."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise error(f"{path}: file not found; expected {what}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{path}: cannot be read ({exc}); expected {what}") from None
    except json.JSONDecodeError as exc:
        raise error(f"{path}: not valid JSON ({exc}); expected {what}") from None


def load_config(cls: type[T], path: str | Path) -> T:
    """`cls` from the JSON file at `path` (strict and typed, see `config_from_dict`)."""
    return config_from_dict(cls, read_json(path, f"a JSON object of {cls.__name__} fields"), f"{path}")
