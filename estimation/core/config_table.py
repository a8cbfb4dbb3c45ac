"""Reading one TOML table of configs/estimation.toml into a frozen config dataclass, checking keys and types."""

from __future__ import annotations

from dataclasses import fields
from typing import TypeVar

T = TypeVar("T")

_KINDS = {"str": str, "int": int, "float": (int, float), "bool": bool}


def config_from_table(cls: type[T], table: dict, section: str, error: type[ValueError]) -> T:
    """cls(**table) with unknown keys and wrong types reported as `error`, naming section.key; ints become floats
    where the field is a float. The dataclass's own __post_init__ then checks the values."""
    kinds = {f.name: f.type for f in fields(cls)}
    kw = {}
    for key, value in table.items():
        if key not in kinds:
            raise error(f"estimation config: unknown key {section}.{key}")
        kind = kinds[key]
        if (isinstance(value, bool) and kind != "bool") or not isinstance(value, _KINDS[kind]):
            raise error(f"estimation config: {section}.{key} = {value!r} is invalid; expected {kind}")
        kw[key] = float(value) if kind == "float" else value
    return cls(**kw)


def check_values(obj: object, section: str, checks: list[tuple[bool, str, str]], error: type[ValueError]) -> None:
    """Raise `error` naming section.key for the first (ok, key, expected) check that fails; for a key written
    'a/b' the value shown is a's."""
    for ok, key, want in checks:
        if not ok:
            value = getattr(obj, key.split("/")[0])
            raise error(f"estimation config: {section}.{key} = {value!r} is invalid; expected {want}")
