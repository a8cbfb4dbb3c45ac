"""Reading TOML tables into frozen config dataclasses, checking tables, keys and types; the config error families."""

from __future__ import annotations

import math
import typing
from collections.abc import Mapping, Sequence
from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A config file or table is invalid: one line `<family> [<file>]: <what>`, naming the table or key."""

    family = "config"

    def __init__(self, what: str, file: str | Path | None = None) -> None:
        self.what, self.file = what, None if file is None else str(file)
        super().__init__(f"{self.family} {self.file}: {what}" if self.file else f"{self.family}: {what}")

    def __reduce__(self) -> tuple[type, tuple[str, str | None]]:
        return type(self), (self.what, self.file)

    def in_file(self, file: str | Path) -> ConfigError:
        """The same error (same type), naming the file it came from."""
        return self if self.file is not None else type(self)(self.what, file)


class RigConfigError(ConfigError):
    """A rig config (configs/rig.toml) is invalid; the message names the table or key."""

    family = "rig config"


class EstimationConfigError(ConfigError):
    """An estimation config (configs/estimation.toml) is invalid; the message names the table or key."""

    family = "estimation config"


def check_tables(data: Mapping[str, Any], valid: Sequence[str], error: type[ConfigError]) -> None:
    """Every top-level entry of a parsed TOML document is a table, and one of `valid` (else `error` naming it)."""
    for name, value in data.items():
        if name not in valid:
            raise error(f"unknown table [{name}]; valid tables: {', '.join(f'[{v}]' for v in valid)}")
        if not isinstance(value, Mapping):
            raise error(f"[{name}] must be a table")


def table_fields(cls: type, table: object, section: str, error: type[ConfigError], *,
                 only: Sequence[str] | None = None, finite: bool = False) -> dict[str, Any]:
    """Checked keyword arguments for the dataclass cls from one TOML table (or for the fields `only` of it).

    Unknown keys and wrong types are `error`s naming section.key (unknown keys list the valid ones); ints become
    floats where the field is a float (and must be finite if `finite`); a tuple[float, ...] field reads a list; a
    dataclass field reads the sub-table of its name."""
    if not isinstance(table, Mapping):
        raise error(f"[{section}] must be a table")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in fields(cls) if only is None or f.name in only]
    out: dict[str, Any] = {}
    for key, value in table.items():
        if key not in names:
            raise error(f"unknown key {section}.{key}; valid keys: {', '.join(names)}")
        out[key] = _typed(value, hints[key], f"{section}.{key}", error, finite)
    return out


def config_from_table(cls: type[T], table: object, section: str, error: type[ConfigError], *,
                      finite: bool = False) -> T:
    """cls(**table) with unknown keys and wrong types reported as `error`, naming section.key (table_fields).
    The dataclass's own __post_init__ then checks the values."""
    return cls(**table_fields(cls, table, section, error, finite=finite))


def _typed(value: object, kind: Any, key: str, error: type[ConfigError], finite: bool) -> object:
    """One value checked against a field's type: str, int, float, bool, tuple[float, ...] or a config dataclass."""
    if is_dataclass(kind):
        return config_from_table(kind, value, key, error, finite=finite)
    if typing.get_origin(kind) is tuple:
        if not isinstance(value, list):
            raise error(f"{key} = {value!r} is invalid; expected a list")
        item = typing.get_args(kind)[0]
        return tuple(_typed(v, item, f"{key}[{i}]", error, finite) for i, v in enumerate(value))
    if kind not in (str, int, float, bool):
        raise TypeError(f"{key}: a config field of type {kind!r} cannot be read from TOML")
    ok = isinstance(value, (int, float) if kind is float else kind) and (kind is bool or not isinstance(value, bool))
    if not ok:
        raise error(f"{key} = {value!r} is invalid; expected {kind.__name__}")
    if kind is float:
        value = float(value)
        if finite and not math.isfinite(value):
            raise error(f"{key} = {value!r} is invalid; expected a finite number")
    return value


def check_values(obj: object, section: str, checks: list[tuple[bool, str, str]], error: type[ConfigError]) -> None:
    """Raise `error` naming section.key for the first (ok, key, expected) check that fails; for a key written
    'a/b' the value shown is a's."""
    for ok, key, want in checks:
        if not ok:
            value = getattr(obj, key.split("/")[0])
            raise error(f"{section}.{key} = {value!r} is invalid; expected {want}")
