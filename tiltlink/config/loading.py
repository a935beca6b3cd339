"""TOML to a validated Config: types, unknown keys with a suggestion, nesting depth; errors name the file."""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import sys
import typing
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

from tiltlink.config.checks import check_text, shown
from tiltlink.config.settings import Config
from tiltlink.errors import ConfigError

MAX_NESTING = 8  # tables and lists in a config file nest at most this deep (the deepest setting needs 4)


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        return f"a list of {len(args)} numbers"
    return {int: "an integer", float: "a number", bool: "true or false", str: "a string"}.get(tp, str(tp))


def _coerce(tp: Any, value: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list) or len(value) != len(args):
            raise ConfigError(f"{key} = {shown(value)}: must be {_type_name(tp)}")
        return tuple(_coerce(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} = {shown(value)}: must be true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key} = {shown(value)}: must be an integer")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key} = {shown(value)}: must be a number")
        try:
            number = float(value)
        except OverflowError:  # an integer beyond the float range (TOML integers are unbounded here)
            raise ConfigError(f"{key} = {shown(value)}: must be a finite number") from None
        if not math.isfinite(number):
            raise ConfigError(f"{key} = {shown(value)}: must be finite")
        return number
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} = {shown(value)}: must be a string")
        check_text(key, value)
        return value
    raise TypeError(f"unsupported settings type {tp!r} for {key}")  # a programming error, not a user's


@functools.cache
def _type_hints(cls: type) -> dict[str, Any]:
    """typing.get_type_hints of a settings class, evaluated once (it was most of a load's 5 ms)."""
    return typing.get_type_hints(cls)


def _build(cls: type, table: dict[str, Any], where: str) -> Any:
    hints = _type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    kwargs: dict[str, Any] = {}
    for key, value in table.items():
        full = f"{where}.{key}" if where else key
        if key not in names:
            close = difflib.get_close_matches(key, names, n=1)
            hint = f"; did you mean '{close[0]}'?" if close else f"; known keys: {', '.join(names)}"
            raise ConfigError(f"unknown key {shown(full)}{hint}")
        tp = hints[key]
        if dataclasses.is_dataclass(tp):
            if not isinstance(value, dict):
                raise ConfigError(f"{full} must be a table ([{full.strip('[]')}])")
            kwargs[key] = _build(tp, value, full)
        elif key == "signing_key" and not isinstance(value, str):  # a secret: its value is never echoed
            raise ConfigError(f"{full}: must be a string of 64 hexadecimal digits, in quotes")
        else:
            kwargs[key] = _coerce(tp, value, full)
    return cls(**kwargs)


def _depth(value: Any, limit: int) -> int:
    """Nesting depth of tables and lists (a scalar: 0), counted up to ``limit + 1`` and no further."""
    if limit < 0 or not isinstance(value, (dict, list)):
        return 0
    items = value.values() if isinstance(value, dict) else value
    return 1 + max((_depth(v, limit - 1) for v in items), default=0)


def config_from_dict(data: dict[str, Any]) -> Config:
    """Builds and validates a Config from parsed TOML. Raises ConfigError."""
    if _depth(data, MAX_NESTING) > MAX_NESTING:
        raise ConfigError(f"tables and lists nest deeper than {MAX_NESTING} levels (no setting needs more than 4)")
    hints = _type_hints(Config)
    kwargs: dict[str, Any] = {}
    for section, table in data.items():
        if section not in hints:
            section = section if section.isprintable() and len(section) <= 40 else shown(section)
            close = difflib.get_close_matches(section, list(hints), n=1)
            hint = f"; did you mean [{close[0]}]?" if close else f"; known sections: {', '.join(hints)}"
            raise ConfigError(f"unknown section [{section}]{hint}")
        if not isinstance(table, dict):
            raise ConfigError(f"{section} must be a table ([{section}]), not a value")
        kwargs[section] = _build(hints[section], table, f"[{section}]")
    config = Config(**kwargs)
    config.validate()
    return config


def load_config(path: str | Path | None) -> Config:
    """Reads a TOML file (or returns the defaults for None). Errors name the file."""
    if path is None:
        config = Config()
        config.validate()
        return config
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    except RecursionError:  # tomllib parses nested arrays and inline tables recursively (~500 deep)
        raise ConfigError(
            f"{path}: tables and lists nest deeper than {MAX_NESTING} levels (no setting needs more than 4)"
        ) from None
    try:
        return config_from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


__all__ = [
    "MAX_NESTING",
    "config_from_dict",
    "load_config",
]
