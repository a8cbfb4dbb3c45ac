"""Fixtures for the driver tests: a fast simulated lab on a real pty and a real loopback socket."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from labkit import lamps_on_the_wire, quick_lab_config, quick_sim_config

from drivers.config import LabConfig
from drivers.digitizer import Digitizer
from drivers.lamp_bank import LampBank
from sim.lab import SimLab, SimLabConfig

ROWS, COLS = 4, 60


def range_hook() -> np.ndarray:
    """A small range image with a known gradient."""
    return np.linspace(0.05, 0.15, ROWS * COLS, dtype=np.float32).reshape(ROWS, COLS)


def texture_hook(lamps: frozenset[int]) -> np.ndarray:
    """Column j is 1.0 exactly when lamp j is on: the image encodes the lit lamps."""
    image = np.zeros((ROWS, COLS, 3), dtype=np.float32)
    image[:, sorted(lamps), :] = 1.0
    return image


def fast_sim_config(tmp_path: Path, **overrides: object) -> SimLabConfig:
    """labkit's quick lab with a turn slow enough to show progress, and a per-test drop folder."""
    return quick_sim_config(tmp_path, **{"scan_seconds": 0.15, "progress_steps": 5, "home_seconds": 0.02,
                                         **overrides})


def fast_lab_config(lab: SimLab, **bank: object) -> LabConfig:
    """lab-sim.toml's driver side pointed at `lab`, with short timeouts."""
    return quick_lab_config(lab, **{"max_on_time": 30.0, **bank})


@pytest.fixture
def make_sim_config(tmp_path: Path) -> Callable[..., SimLabConfig]:
    """fast_sim_config bound to this test's tmp_path."""
    return lambda **overrides: fast_sim_config(tmp_path, **overrides)


@pytest.fixture
def make_lab_config() -> Callable[..., LabConfig]:
    """fast_lab_config as a fixture (lab, **lamp bank overrides)."""
    return fast_lab_config


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[SimLab]:
    """A running simulated lab (TCP relay board, two-32ch)."""
    with SimLab(fast_sim_config(tmp_path), render_range=range_hook, render_texture=texture_hook) as lab:
        yield lab


@pytest.fixture
def lab_config(lab: SimLab) -> LabConfig:
    """Driver configuration for `lab`."""
    return fast_lab_config(lab)


@pytest.fixture
def digitizer(lab_config: LabConfig) -> Iterator[Digitizer]:
    """A Digitizer on the lab's pty."""
    with Digitizer(lab_config.digitizer) as dig:
        yield dig


@pytest.fixture
def bank(lab_config: LabConfig) -> Iterator[LampBank]:
    """A connected LampBank on the lab's relay board."""
    with LampBank(lab_config.lamp_bank) as bank:
        yield bank


@pytest.fixture
def wire_lamps(lab: SimLab) -> Callable[[], list[int]]:
    """Lamps on, as read back over Modbus by a separate plain pymodbus client."""
    return lambda: lamps_on_the_wire(lab)
