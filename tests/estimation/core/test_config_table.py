"""The estimation package's one TOML table -> frozen dataclass checker."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import pytest

from estimation.core.config_table import (
    ConfigError,
    EstimationConfigError,
    RigConfigError,
    check_tables,
    check_values,
    config_from_table,
    table_fields,
)


@dataclass(frozen=True)
class Inner:
    """A sub-table."""

    depth: float = 1.0


@dataclass(frozen=True)
class Knobs:
    """A table with one field of each kind."""

    name: str = "a"
    count: int = 1
    scale: float = 1.0
    on: bool = True
    gains: tuple[float, ...] = ()
    inner: Inner = field(default_factory=Inner)


def test_table_becomes_the_dataclass_with_ints_as_floats_and_lists_as_tuples():
    cfg = config_from_table(Knobs, {"scale": 2, "gains": [1, 2.5], "inner": {"depth": 3}}, "knobs",
                            EstimationConfigError)
    assert cfg == Knobs(scale=2.0, gains=(1.0, 2.5), inner=Inner(depth=3.0))
    assert isinstance(cfg.scale, float) and isinstance(cfg.inner.depth, float)


def test_unknown_key_names_the_dotted_key_and_lists_the_valid_ones():
    with pytest.raises(EstimationConfigError) as e:
        config_from_table(Knobs, {"inner": {"dpeth": 2.0}}, "knobs", EstimationConfigError)
    assert str(e.value) == "estimation config: unknown key knobs.inner.dpeth; valid keys: depth"


@pytest.mark.parametrize(("table", "key"), [
    ({"count": 1.5}, "knobs.count"), ({"count": True}, "knobs.count"), ({"scale": "big"}, "knobs.scale"),
    ({"on": 1}, "knobs.on"), ({"name": 3}, "knobs.name"), ({"gains": 1.0}, "knobs.gains"),
    ({"gains": [1.0, "x"]}, "knobs.gains[1]"), ({"inner": 2}, "[knobs.inner] must be a table"),
])
def test_wrong_type_names_the_key(table, key):
    with pytest.raises(RigConfigError, match=key.replace(".", r"\.").replace("[", r"\[")):
        config_from_table(Knobs, table, "knobs", RigConfigError)


def test_non_finite_float_is_refused_only_when_asked():
    assert math.isinf(config_from_table(Knobs, {"scale": math.inf}, "knobs", RigConfigError).scale)
    with pytest.raises(RigConfigError, match="knobs.scale = inf is invalid; expected a finite number"):
        config_from_table(Knobs, {"scale": math.inf}, "knobs", RigConfigError, finite=True)


def test_only_restricts_the_valid_keys_to_those_fields():
    assert table_fields(Knobs, {"count": 2}, "a", RigConfigError, only=["count"]) == {"count": 2}
    with pytest.raises(RigConfigError, match="unknown key a.scale; valid keys: count$"):
        table_fields(Knobs, {"scale": 2.0}, "a", RigConfigError, only=["count"])


def test_unknown_table_is_named_with_the_valid_tables():
    with pytest.raises(RigConfigError, match=r"^rig config: unknown table \[lamp\]; valid tables: \[scan\], "
                                             r"\[lamps\]$"):
        check_tables({"scan": {}, "lamp": {}}, ("scan", "lamps"), RigConfigError)


def test_check_values_names_the_first_failing_key():
    with pytest.raises(EstimationConfigError, match=r"^estimation config: knobs.count = 1 is invalid; expected > 1$"):
        check_values(Knobs(), "knobs", [(True, "scale", "> 0"), (False, "count", "> 1")], EstimationConfigError)


def test_error_names_its_file_and_keeps_its_type():
    error = RigConfigError("scan.n_rows = 1 is invalid").in_file("rig.toml")
    assert type(error) is RigConfigError and isinstance(error, ConfigError) and isinstance(error, ValueError)
    assert str(error) == "rig config rig.toml: scan.n_rows = 1 is invalid"
