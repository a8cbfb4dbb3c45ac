"""Where the project's configuration files live, and the one strict loader of every config file (rig, estimation, lab).

A config file is parsed once here; its kind is told from its tables, a file of another kind is refused by name, and
an unknown table is an error naming it and listing the valid ones. The tables' keys are then checked by their
owners (estimation.core.config_table for rig and estimation, drivers.config for the lab). Every error is one line,
`<kind> config <file>: <what>`, of the family's type: RigConfigError, EstimationConfigError, LabConfigError.
"""

from __future__ import annotations

import tomllib
from collections.abc import Callable, Mapping
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

from app.image_size import check_fits, check_sides
from estimation.core.config_table import ConfigError, EstimationConfigError, RigConfigError, check_tables
from estimation.core.rig import RIG_TABLES, RigConfig, rig_from_dict

T = TypeVar("T")

# configs/ of the checkout, installed as this package (pyproject.toml's package-dir): the editable install reads
# the checkout's files, a wheel its own copies.
DEFAULT_CONFIGS = "app.default_configs"

RIG, ESTIMATION, LAB = "rig", "estimation", "lab"
TABLES: dict[str, tuple[str, ...]] = {
    RIG: RIG_TABLES,
    ESTIMATION: ("planner", "local", "radiosity", "photon"),
    LAB: ("digitizer", "lamp_bank", "sim", "acquisition", "cluster"),
}


class LabConfigError(ConfigError):
    """A lab config (configs/lab-sim.toml, configs/lab-example.toml) is invalid; the message names the table or
    key."""

    family = "lab config"


ERRORS: dict[str, type[ConfigError]] = {RIG: RigConfigError, ESTIMATION: EstimationConfigError, LAB: LabConfigError}


def configs_dir() -> Path:
    """The folder of the shipped default configs (rig.toml, estimation.toml, lab-sim.toml, lab-example.toml).

    In a source checkout (an editable install, or a git worktree on PYTHONPATH) that is the checkout's own configs/
    beside app/, so each checkout reads its own; an installed wheel carries them as the package app.default_configs.
    """
    checkout = Path(__file__).resolve().parent.parent / "configs"
    if (checkout / "rig.toml").is_file():
        return checkout
    return Path(str(resources.files(DEFAULT_CONFIGS)))


def config_kind(data: Mapping[str, Any]) -> str | None:
    """The kind (RIG, ESTIMATION, LAB) whose tables a parsed config has; None when none or several kinds' do."""
    kinds = [kind for kind, tables in TABLES.items() if any(name in tables for name in data)]
    return kinds[0] if len(kinds) == 1 else None


def check_config(data: Mapping[str, Any], kind: str) -> None:
    """A parsed config is of this kind (else refused by its kind's name) and has only this kind's tables."""
    error = ERRORS[kind]
    other = config_kind(data)
    if other is not None and other != kind:
        raise error(f"it is {_a(other)} config, not {_a(kind)} config (its tables: "
                    f"{', '.join(f'[{name}]' for name in data)})")
    check_tables(data, TABLES[kind], error)


def read_config(path: str | Path, kind: str) -> dict[str, Any]:
    """The parsed TOML of a config file of this kind, its tables checked (check_config); errors name the file."""
    error = ERRORS[kind]
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise error("does not exist", path) from None
    except (OSError, UnicodeDecodeError) as e:
        raise error(f"cannot be read ({_one_line(e)})", path) from None
    except tomllib.TOMLDecodeError as e:
        raise error(f"is not valid TOML ({_one_line(e)})", path) from None
    try:
        check_config(data, kind)
    except ConfigError as e:
        raise e.in_file(path) from None
    return data


def load_config(path: str | Path, kind: str, build: Callable[[dict[str, Any]], T]) -> T:
    """build(the checked tables of a config file of this kind); a ConfigError from build is re-raised (same type)
    naming the file."""
    data = read_config(path, kind)
    try:
        return build(data)
    except ConfigError as e:
        raise e.in_file(path) from None


def rig_for(path: str | Path | None, n_rows: int | None = None, n_cols: int | None = None) -> RigConfig:
    """The rig from a TOML file (default configs/rig.toml, else the RIG.md defaults), at an optional size (None =
    the rig's; 0 is an error), refused (ImageSizeError) when this machine's memory cannot hold an image of it."""
    check_sides(n_rows, n_cols)
    default = configs_dir() / "rig.toml"
    if path is not None:
        rig = load_config(path, RIG, rig_from_dict)
    elif default.is_file():
        rig = load_config(default, RIG, rig_from_dict)
    else:
        rig = RigConfig()
    return check_fits(rig.with_size(n_rows, n_cols))


def _a(kind: str) -> str:
    """'a rig', 'an estimation'."""
    return f"{'an' if kind[0] in 'aeiou' else 'a'} {kind}"


def _one_line(exc: Exception) -> str:
    """An exception's text on one line."""
    return " ".join(str(exc).split())


def config_comments(path: str | Path) -> dict[str, dict[str, str]]:
    """The documentation a config file carries for its keys: {table: {key: its '#' comment}}, a comment continued
    on the following comment-only lines included (the shipped configs document every knob this way)."""
    out: dict[str, dict[str, str]] = {}
    table, last = "", None
    for raw in Path(path).read_text(encoding="utf-8").splitlines():
        line = raw.strip()
        if line.startswith("[") and line.endswith("]"):
            table, last = line.strip("[] "), None
        elif line.startswith("#"):
            if last is not None and raw[:1].isspace():             # an indented comment continues the last key's
                out[table][last] += " " + line.lstrip("# ").strip()
            else:
                last = None
        elif "=" in line:
            key, _, rest = line.partition("=")
            last = key.strip()
            out.setdefault(table, {})[last] = rest.partition("#")[2].strip() if "#" in rest else ""
        else:
            last = None
    return out
