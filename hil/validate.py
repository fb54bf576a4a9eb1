"""Small helpers that read typed, range-checked fields out of parsed TOML tables.

Why: every config error must name the file, the field (dotted path) and what is allowed, and
unknown keys must be refused (a typo in a safety limit must not be silently ignored).
"""
from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from hil.errors import ConfigError


class Table:
    """A TOML table with its file and dotted path, consumed field by field."""

    def __init__(self, data: Mapping[str, Any], path: str, prefix: str = "") -> None:
        if not isinstance(data, Mapping):
            raise ConfigError(path, prefix or "<root>", f"must be a table, got {type(data).__name__}")
        self.data = dict(data)
        self.path = path
        self.prefix = prefix
        self._used: set[str] = set()

    def field(self, key: str) -> str:
        return f"{self.prefix}.{key}" if self.prefix else key

    def error(self, key: str, problem: str) -> ConfigError:
        return ConfigError(self.path, self.field(key), problem)

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = ...) -> Any:
        self._used.add(key)
        if key not in self.data:
            if default is ...:
                raise self.error(key, "is required")
            return default
        return self.data[key]

    def table(self, key: str, *, required: bool = False) -> "Table":
        value = self.raw(key, ... if required else {})
        if not isinstance(value, Mapping):
            raise self.error(key, f"must be a table, got {type(value).__name__}")
        return Table(value, self.path, self.field(key))

    def tables(self, key: str) -> list["Table"]:
        value = self.raw(key, [])
        if not isinstance(value, list) or not all(isinstance(v, Mapping) for v in value):
            raise self.error(key, "must be an array of tables ([[...]])")
        return [Table(v, self.path, f"{self.field(key)}[{i}]") for i, v in enumerate(value)]

    def string(self, key: str, default: Any = ..., *, choices: Iterable[str] | None = None) -> str:
        value = self.raw(key, default)
        if not isinstance(value, str):
            raise self.error(key, f"must be a string, got {value!r}")
        if choices is not None:
            allowed = tuple(choices)
            if value not in allowed:
                raise self.error(key, f"must be one of {', '.join(allowed)}; got {value!r}")
        return value

    def boolean(self, key: str, default: Any = ...) -> bool:
        value = self.raw(key, default)
        if not isinstance(value, bool):
            raise self.error(key, f"must be true or false, got {value!r}")
        return value

    def number(self, key: str, default: Any = ..., *, lo: float | None = None, hi: float | None = None,
               lo_open: bool = False, integer: bool = False) -> float:
        value = self.raw(key, default)
        return check_number(self, key, value, lo=lo, hi=hi, lo_open=lo_open, integer=integer)

    def integer(self, key: str, default: Any = ..., *, lo: int | None = None, hi: int | None = None) -> int:
        return int(self.number(key, default, lo=lo, hi=hi, integer=True))

    def numbers(self, key: str, default: Any = ..., *, length: int | None = None,
                lo: float | None = None, hi: float | None = None) -> list[float]:
        value = self.raw(key, default)
        if isinstance(value, (int, float)) and not isinstance(value, bool) and length is not None:
            value = [value] * length
        if not isinstance(value, list):
            raise self.error(key, f"must be a list of numbers, got {value!r}")
        if length is not None and len(value) != length:
            raise self.error(key, f"must have {length} values (one per joint), got {len(value)}")
        return [check_number(self, f"{key}[{i}]", v, lo=lo, hi=hi) for i, v in enumerate(value)]

    def finish(self) -> None:
        """Refuse keys nobody read: they are typos or unsupported options."""
        unknown = sorted(set(self.data) - self._used)
        if unknown:
            raise self.error(unknown[0], f"unknown key (allowed here: {', '.join(sorted(self._used)) or 'none'})")


def check_number(table: Table, key: str, value: Any, *, lo: float | None = None, hi: float | None = None,
                 lo_open: bool = False, integer: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise table.error(key, f"must be a number, got {value!r}")
    if integer and not isinstance(value, int):
        raise table.error(key, f"must be an integer, got {value!r}")
    if not math.isfinite(value):
        raise table.error(key, f"must be finite, got {value!r}")
    if lo is not None and (value <= lo if lo_open else value < lo):
        raise table.error(key, f"must be {'>' if lo_open else '>='} {lo}{_range(lo, hi, lo_open)}, got {value!r}")
    if hi is not None and value > hi:
        raise table.error(key, f"must be <= {hi}{_range(lo, hi, lo_open)}, got {value!r}")
    return value


def _range(lo: float | None, hi: float | None, lo_open: bool) -> str:
    if lo is None or hi is None:
        return ""
    return f" (allowed: {'(' if lo_open else '['}{lo}, {hi}])"


def per_joint(values: Sequence[float] | float, n: int) -> list[float]:
    if isinstance(values, (int, float)):
        return [float(values)] * n
    return [float(v) for v in values]


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; a missing file or a syntax error is a ConfigError naming the file."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(str(path), "<file>", "does not exist") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(str(path), "<syntax>", str(err)) from None
    except UnicodeDecodeError as err:
        raise ConfigError(str(path), "<file>", f"is not UTF-8 text: {err}") from None
    except IsADirectoryError:
        raise ConfigError(str(path), "<file>", "is a directory, not a TOML file") from None
    except OSError as err:
        raise ConfigError(str(path), "<file>", f"cannot be read ({err.strerror or err})") from None
