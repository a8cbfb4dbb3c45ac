"""Where the project's configuration files live, and reading the rig for a command."""

from __future__ import annotations

from pathlib import Path

from estimation.core.rig import RigConfig, load_rig


def configs_dir() -> Path:
    """The configs/ folder of this checkout (installed editable, as the README does)."""
    return Path(__file__).resolve().parent.parent / "configs"


def rig_for(path: str | Path | None, n_rows: int | None = None, n_cols: int | None = None) -> RigConfig:
    """The rig from a TOML file (default configs/rig.toml, else the RIG.md defaults), at an optional size."""
    default = configs_dir() / "rig.toml"
    if path is not None:
        rig = load_rig(path)
    elif default.is_file():
        rig = load_rig(default)
    else:
        rig = RigConfig()
    return rig.with_size(n_rows, n_cols)
