"""Strict JSON round-trips for the project's config dataclasses (one implementation for all of them).

`config_from_dict` rebuilds a (possibly nested) dataclass from a dictionary; an unknown key is an
error that names the closest valid key, lists become tuples where the field is a tuple.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import os
import typing
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


def config_from_dict(cls: type[T], data: Any, where: str | None = None) -> T:
    """Build dataclass `cls` from `data`; nested dataclass fields are built recursively."""
    where = where or cls.__name__
    if not isinstance(data, dict):
        raise TypeError(f"{where}: expected a dictionary, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in fields:
            raise closest_key_error(where, key, fields)
        hint = _dataclass_in(hints[key])
        if hint is not None and isinstance(value, dict):
            value = config_from_dict(hint, value, f"{where}.{key}")
        elif isinstance(value, list) and typing.get_origin(hints[key]) is tuple:
            value = tuple(value)
        kwargs[key] = value
    return cls(**kwargs)


def _dataclass_in(hint: Any) -> type | None:
    """The dataclass a field holds: `C` for `C`, `C | None` and `Optional[C]`; else None."""
    if dataclasses.is_dataclass(hint):
        return hint
    for arg in typing.get_args(hint):
        if dataclasses.is_dataclass(arg):
            return arg
    return None


def closest_key_error(where: str, key: str, valid) -> KeyError:
    """The error for an unknown key or name, naming the closest valid one."""
    valid = list(valid)
    close = difflib.get_close_matches(key, valid, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else f" (valid: {sorted(valid)})"
    return KeyError(f"{where}: unknown key {key!r}{hint}")


def save_config(config: Any, path: str | Path) -> None:
    """Write `config` as JSON atomically (a temporary file renamed into place), so that a process
    reading it meanwhile never sees half a file."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.tmp.{os.getpid()}")
    tmp.write_text(json.dumps(dataclasses.asdict(config), indent=2) + "\n")
    tmp.replace(path)


def load_config(cls: type[T], path: str | Path) -> T:
    try:
        data = json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc}); expected a {cls.__name__} dictionary") from exc
    return config_from_dict(cls, data, f"{path}")
