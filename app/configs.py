"""Where the project's configuration files live, and reading the rig for a command."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from estimation.core.rig import RigConfig, load_rig

# configs/ of the checkout, installed as this package (pyproject.toml's package-dir): the editable install reads
# the checkout's files, a wheel its own copies.
DEFAULT_CONFIGS = "app.default_configs"


def configs_dir() -> Path:
    """The folder of the shipped default configs (rig.toml, estimation.toml, lab-sim.toml, lab-example.toml)."""
    return Path(str(resources.files(DEFAULT_CONFIGS)))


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
