"""The [acquisition] table of a lab TOML: image-check limits and the capture retry budget."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app.configs import LAB, read_config
from drivers.config import table_fields
from drivers.errors import ConfigError

SECTION = "acquisition"


@dataclass(frozen=True)
class AcquisitionConfig:
    """How captures are checked and how often a failed texture scan is repeated."""

    black_level: float = 0.25
    min_lit_fraction: float = 0.01
    capture_retries: int = 1

    def __post_init__(self) -> None:
        if not self.black_level >= 0:
            raise ConfigError(f"{SECTION}.black_level", f"must be >= 0, got {self.black_level}")
        if not 0 < self.min_lit_fraction <= 1:
            raise ConfigError(f"{SECTION}.min_lit_fraction", f"must be in (0, 1], got {self.min_lit_fraction}")
        if self.capture_retries < 0:
            raise ConfigError(f"{SECTION}.capture_retries", f"must be >= 0, got {self.capture_retries}")


def load_acquisition_config(path: str | Path) -> AcquisitionConfig:
    """[acquisition] of a lab TOML file (missing table = the defaults), the file read by app.configs.read_config."""
    return parse_acquisition_config(read_config(path, LAB).get(SECTION, {}))


def parse_acquisition_config(table: Any) -> AcquisitionConfig:
    """Validate an [acquisition] table: known keys, numbers where numbers belong (drivers.config.table_fields)."""
    if not isinstance(table, dict):
        raise ConfigError(SECTION, "must be a table")
    return AcquisitionConfig(**table_fields(AcquisitionConfig, table, SECTION))
