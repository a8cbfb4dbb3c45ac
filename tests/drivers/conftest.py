"""Fixtures for the driver tests: a fast simulated lab on a real pty and a real loopback socket."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from pymodbus.client import ModbusTcpClient

from drivers.config import LabConfig, load_lab_config
from drivers.digitizer import Digitizer
from drivers.lamp_bank import LampBank
from sim.lab import SimLab, SimLabConfig, load_sim_config

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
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
    """lab-sim.toml with a quick turn and a per-test drop folder."""
    base = load_sim_config(CONFIGS / "lab-sim.toml")
    values: dict[str, object] = {"scan_seconds": 0.15, "progress_steps": 5, "home_seconds": 0.02,
                                 "drop_folder": str(tmp_path / "drop")}
    values.update(overrides)
    return dataclasses.replace(base, **values)


def fast_lab_config(lab: SimLab, **bank: object) -> LabConfig:
    """lab-sim.toml's driver side pointed at `lab`, with short timeouts."""
    cfg = load_lab_config(CONFIGS / "lab-sim.toml").with_endpoints(**lab.endpoints())
    dig = dataclasses.replace(cfg.digitizer, timeout=0.2, retries=2, retry_delay=0.02, progress_timeout=0.4,
                              scan_timeout=5.0, image_timeout=1.0, image_settle=0.0, home_timeout=1.0)
    values: dict[str, object] = {"timeout": 0.2, "retries": 2, "inter_frame_delay": 0.001, "max_on_time": 30.0}
    values.update(bank)
    return LabConfig(dig, dataclasses.replace(cfg.lamp_bank, **values))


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

    def read() -> list[int]:
        host, port = lab.modbus_address
        client = ModbusTcpClient(host, port=port, timeout=1, retries=0)
        assert client.connect()
        try:
            bits = {}
            for unit in lab.lamp_state.units:
                rr = client.read_coils(0, count=lab.config.board_coils, device_id=unit)
                assert not rr.isError(), rr
                bits[unit] = rr.bits
            return [lamp for lamp, (unit, coil) in enumerate(lab.config.mapping) if bits[unit][coil]]
        finally:
            client.close()

    return read
