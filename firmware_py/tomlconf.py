"""Load frozen dataclasses from TOML with strict key and type checking."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import stat
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from firmware_py.errors import ConfigError

T = TypeVar("T")
MAX_TOML_BYTES = 16 << 20  # a parameter file is far smaller; a device or a log is not one
MAX_MAGNITUDE = 1e12  # of any number in a parameter file: beyond every physical range here


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file (UTF-8, a byte-order mark allowed), turning every read, decode or
    parse failure into a ConfigError."""
    try:
        if not stat.S_ISREG(os.stat(path).st_mode) and not os.path.isdir(path):
            raise ConfigError(f"{path}: not a regular file")  # a device or pipe: never ends
        with open(path, "rb") as f:
            data = f.read(MAX_TOML_BYTES + 1)
        if len(data) > MAX_TOML_BYTES:
            raise ConfigError(f"{path}: larger than {MAX_TOML_BYTES >> 20} MiB, not a "
                              "parameter file")
        return tomllib.loads(data.decode("utf-8-sig"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a folder, not a TOML file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a text file (byte {exc.start} is not UTF-8)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None


def from_mapping(cls: type[T], data: dict[str, Any], where: str = "") -> T:
    """Build dataclass ``cls`` from ``data``; unknown keys and wrong types are ConfigErrors."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{where}.{key}" if where else key
        if key not in fields:
            raise ConfigError(f"unknown parameter '{name}'")
        kwargs[key] = _coerce(hints[key], value, name)
    for key, f in fields.items():
        if key not in kwargs and f.default is f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"'{where}.{key}' is required" if where else
                              f"'{key}' is required")
    return cls(**kwargs)  # __post_init__ checks name their own keys


def replace(obj: T, overrides: dict[str, Any], where: str = "") -> T:
    """Return ``obj`` with nested ``overrides`` applied, with the same checks as from_mapping."""
    merged = _merge(as_dict(obj), overrides)
    return from_mapping(type(obj), merged, where)


def as_dict(obj: Any) -> dict[str, Any]:
    """A dataclass as a plain nested dict (for TOML/JSON output)."""
    return dataclasses.asdict(obj)


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def _coerce(hint: Any, value: Any, name: str) -> Any:
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ConfigError(f"'{name}' must be a table")
        return from_mapping(hint, value, name)  # type: ignore[arg-type]
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None:
            return None
        return _coerce(args[0], value, name)
    if origin is typing.Literal:
        allowed = typing.get_args(hint)
        if value not in allowed:
            raise ConfigError(f"'{name}' must be one of {', '.join(map(repr, allowed))}")
        return value
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"'{name}' must be a table")
        key_hint, item = typing.get_args(hint)
        return {_coerce(key_hint, k, f"{name}.{k}"): _coerce(item, v, f"{name}.{k}")
                for k, v in value.items()}
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"'{name}' must be a list")
        (item,) = typing.get_args(hint)[:1]
        return tuple(_coerce(item, v, name) for v in value)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"'{name}' must be a number, got {value!r}")
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"'{name}' must be finite")
        if abs(value) > MAX_MAGNITUDE:  # an int of any size compares exactly
            raise ConfigError(f"'{name}' is out of range (|value| <= {MAX_MAGNITUDE:g})")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"'{name}' must be an integer, got {value!r}")
        if abs(value) > MAX_MAGNITUDE:
            raise ConfigError(f"'{name}' is out of range (|value| <= {MAX_MAGNITUDE:g})")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"'{name}' must be true or false")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"'{name}' must be a string")
        return value
    raise ConfigError(f"'{name}': unsupported parameter type {hint!r}")


def require(cond: bool, message: str) -> None:
    """Raise ConfigError(message) unless cond; used by dataclass __post_init__ checks."""
    if not cond:
        raise ConfigError(message)


def dumps(data: dict[str, Any]) -> str:
    """A nested dict of scalars, strings and lists as TOML (the subset this project writes)."""
    lines: list[str] = []
    _dump_table(data, [], lines)
    return "\n".join(lines).lstrip("\n") + "\n"


def _dump_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return repr(v)
    if isinstance(v, float):
        if math.isnan(v):
            raise ConfigError("cannot write nan to TOML")
        return ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_dump_value(x) for x in v) + "]"
    if isinstance(v, dict):  # an inline table (inside an array of tables)
        return "{" + ", ".join(f"{k} = {_dump_value(x)}" for k, x in v.items()) + "}"
    raise ConfigError(f"cannot write {type(v).__name__} to TOML")


def _dump_table(data: dict[str, Any], path: list[str], lines: list[str]) -> None:
    scalars = {k: v for k, v in data.items() if not isinstance(v, dict)}
    tables = {k: v for k, v in data.items() if isinstance(v, dict)}
    if path and scalars:
        lines.append(f"\n[{'.'.join(path)}]")
    lines.extend(f"{k} = {_dump_value(v)}" for k, v in scalars.items())
    for k, v in tables.items():
        _dump_table(v, [*path, k], lines)
