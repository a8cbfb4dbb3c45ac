"""The simulated lab: digitizer (pty) and relay board (Modbus) in one process over one LampState."""

from __future__ import annotations

import argparse
import logging
import math
import shutil
import sys
import time
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from sim.digitizer_device import DigitizerDevice, DigitizerFaults, RenderRange, RenderTexture
from sim.drop_folder import make_drop_folder
from sim.relay_board import LampState, RelayBoard, RelayFaults, Trigger, check_bind

log = logging.getLogger(__name__)
N_LAMPS = 60


class LabConfigError(ValueError):
    """A simulated-lab configuration value is invalid; the message names the key."""


def builtin_profiles() -> dict[str, dict[str, Any]]:
    """The relay-board profiles the drivers ship (same data as drivers.config.builtin_profiles, test-pinned)."""
    return {
        "two-32ch": {
            "board_coils": 32,
            "blocks": [
                {"unit": 1, "first_lamp": 0, "first_coil": 0, "count": 30},
                {"unit": 2, "first_lamp": 30, "first_coil": 0, "count": 30},
            ],
        },
        "one-64ch": {
            "board_coils": 64,
            "blocks": [{"unit": 1, "first_lamp": 0, "first_coil": 0, "count": 60}],
        },
    }


@dataclass
class SimLabConfig:
    """What the lab simulates; endpoints and profile come from the same TOML the drivers read."""

    drop_folder: str = ""
    modbus_transport: str = "tcp"
    host: str = "127.0.0.1"
    port: int = 0
    baudrate: int = 19200
    profile: str = "two-32ch"
    board_coils: int = 32
    mapping: tuple[tuple[int, int], ...] = ()
    allow_non_loopback: bool = False
    scan_seconds: float = 1.0
    progress_steps: int = 10
    home_seconds: float = 0.2
    image_rows: int = 64
    image_cols: int = 64
    range_noise: float = 0.0      # sd (m) of Gaussian range noise along each ray of a scene's range scan
    digitizer_faults: DigitizerFaults = field(default_factory=DigitizerFaults)
    relay_faults: RelayFaults = field(default_factory=RelayFaults)

    def __post_init__(self) -> None:
        if not self.mapping:
            self.board_coils, self.mapping = profile_mapping(self.profile, {})


def profile_mapping(name: str, tables: Mapping[str, Any]) -> tuple[int, tuple[tuple[int, int], ...]]:
    """(board coils, lamp -> (unit, coil)) of a profile from config tables or the built-ins."""
    spec = tables.get(name, builtin_profiles().get(name))
    key = f"lamp_bank.profiles.{name}"
    if not isinstance(spec, Mapping):
        raise LabConfigError(f"config lamp_bank.profile: unknown profile {name!r}")
    try:
        mapping: dict[int, tuple[int, int]] = {}
        for block in spec["blocks"]:
            for k in range(int(block["count"])):
                mapping[int(block["first_lamp"]) + k] = (int(block["unit"]), int(block["first_coil"]) + k)
        board_coils = int(spec["board_coils"])
    except (KeyError, TypeError, ValueError) as exc:
        raise LabConfigError(f"config {key}: malformed profile ({exc})") from exc
    if sorted(mapping) != list(range(N_LAMPS)) or any(not 0 <= c < board_coils for _, c in mapping.values()):
        raise LabConfigError(f"config {key}: must map lamps 0..{N_LAMPS - 1} onto coils 0..{board_coils - 1}")
    return board_coils, tuple(mapping[lamp] for lamp in range(N_LAMPS))


def load_sim_config(path: str | Path) -> SimLabConfig:
    """Read the simulated-lab view of a lab TOML file."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise LabConfigError(f"config {path}: cannot read: {exc}") from exc
    return parse_sim_config(data)


def parse_sim_config(data: Mapping[str, Any]) -> SimLabConfig:
    """Validate [sim] (and the endpoints in [digitizer] / [lamp_bank]) of a parsed lab TOML."""
    dig, bank, sim = (_table(data, name) for name in ("digitizer", "lamp_bank", "sim"))
    sim = dict(sim)
    faults = _table(sim, "faults", "sim.faults")
    sim.pop("faults", None)
    out: dict[str, Any] = {
        "drop_folder": _get(dig, "drop_folder", str, "", "digitizer"),
        "modbus_transport": _get(bank, "transport", str, "tcp", "lamp_bank"),
        "host": _get(bank, "host", str, "127.0.0.1", "lamp_bank"),
        "port": _get(bank, "port", int, 0, "lamp_bank"),
        "baudrate": _get(bank, "baudrate", int, 19200, "lamp_bank"),
        "profile": _get(bank, "profile", str, "two-32ch", "lamp_bank"),
    }
    out["board_coils"], out["mapping"] = profile_mapping(out["profile"], _table(bank, "profiles", "lamp_bank.profiles"))
    simple = {"allow_non_loopback": bool, "scan_seconds": float, "progress_steps": int, "home_seconds": float,
              "image_rows": int, "image_cols": int, "range_noise": float}
    for key in sim:
        if key not in simple:
            raise LabConfigError(f"config sim.{key}: unknown key; valid keys: {', '.join([*simple, 'faults'])}")
        out[key] = _get(sim, key, simple[key], None, "sim")
    for key in ("scan_seconds", "progress_steps", "image_rows", "image_cols"):
        if key in out and out[key] <= 0:
            raise LabConfigError(f"config sim.{key}: must be > 0")
    if "range_noise" in out and not (math.isfinite(out["range_noise"]) and out["range_noise"] >= 0):
        raise LabConfigError("config sim.range_noise: must be a finite number of metres >= 0")
    if out["modbus_transport"] not in ("tcp", "rtu"):
        raise LabConfigError("config lamp_bank.transport: expected 'tcp' or 'rtu'")
    out["digitizer_faults"] = _faults(DigitizerFaults, _table(faults, "digitizer", "sim.faults.digitizer"),
                                      "sim.faults.digitizer")
    out["relay_faults"] = _faults(RelayFaults, _table(faults, "relay", "sim.faults.relay"), "sim.faults.relay")
    if not set(faults) <= {"digitizer", "relay"}:
        raise LabConfigError(f"config sim.faults.{sorted(set(faults) - {'digitizer', 'relay'})[0]}: unknown key; "
                             "valid keys: digitizer, relay")
    return SimLabConfig(**out)


def _table(data: Mapping[str, Any], name: str, key: str | None = None) -> Mapping[str, Any]:
    """A sub-table (missing = empty)."""
    value = data.get(name, {})
    if not isinstance(value, Mapping):
        raise LabConfigError(f"config {key or name}: must be a table")
    return value


def _get(table: Mapping[str, Any], key: str, kind: type, default: Any, section: str) -> Any:
    """One typed value."""
    if key not in table:
        return default
    value = table[key]
    ok = isinstance(value, kind) and not (kind is not bool and isinstance(value, bool))
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value, ok = float(value), True
    if not ok:
        raise LabConfigError(f"config {section}.{key}: expected {kind.__name__}, got {value!r}")
    return value


def _faults(cls: type, table: Mapping[str, Any], section: str) -> Any:
    """A fault dataclass from its table: Trigger fields are inline tables, the rest plain values."""
    faults = cls()
    kinds = {f.name: f for f in fields(cls)}
    for key, value in table.items():
        if key not in kinds:
            raise LabConfigError(f"config {section}.{key}: unknown fault; valid keys: {', '.join(kinds)}")
        current = getattr(faults, key)
        try:
            if isinstance(current, Trigger):
                setattr(faults, key, Trigger.from_table(value, f"config {section}.{key}"))
            elif isinstance(current, set):
                if not isinstance(value, list) or not all(isinstance(v, int) and 0 <= v < N_LAMPS for v in value):
                    raise ValueError(f"config {section}.{key}: expected a list of lamp numbers")
                setattr(faults, key, set(value))
            else:
                setattr(faults, key, _get(table, key, type(current), None, section))
        except ValueError as exc:
            raise LabConfigError(str(exc)) from exc
    code = getattr(faults, "exception_code", 4)
    if code not in (1, 2, 3, 4, 5, 6, 8, 10, 11):
        raise LabConfigError(f"config {section}.exception_code: not a Modbus exception code: {code}")
    return faults


def flat_range(rows: int, cols: int) -> RenderRange:
    """A synthetic range hook: every pixel at 0.1 m from the axis."""
    return lambda: np.full((rows, cols), 0.1, dtype=np.float32)


def flat_texture(rows: int, cols: int) -> RenderTexture:
    """A synthetic texture hook: a flat image whose value is 0.01 per lamp on."""
    return lambda lamps: np.full((rows, cols, 3), 0.01 * len(lamps), dtype=np.float32)


class SimLab:
    """Starts the relay board and the digitizer; exposes their endpoints and the shared LampState."""

    def __init__(
        self,
        config: SimLabConfig | str | Path,
        render_range: RenderRange | None = None,
        render_texture: RenderTexture | None = None,
    ) -> None:
        self.config = config if isinstance(config, SimLabConfig) else load_sim_config(config)
        cfg = self.config
        if cfg.modbus_transport == "tcp":
            check_bind(cfg.host, cfg.allow_non_loopback)
        self.lamp_state = LampState(cfg.mapping, cfg.board_coils)
        self._own_drop = not cfg.drop_folder
        self.drop_folder = make_drop_folder() if self._own_drop else Path(cfg.drop_folder)
        self.relay_board = RelayBoard(
            self.lamp_state, transport=cfg.modbus_transport, host=cfg.host, port=cfg.port, baudrate=cfg.baudrate,
            faults=cfg.relay_faults, allow_non_loopback=cfg.allow_non_loopback,
        )
        self.digitizer = DigitizerDevice(
            self.drop_folder,
            render_range or flat_range(cfg.image_rows, cfg.image_cols),
            render_texture or flat_texture(cfg.image_rows, cfg.image_cols),
            self.lamp_state,
            scan_seconds=cfg.scan_seconds, progress_steps=cfg.progress_steps, home_seconds=cfg.home_seconds,
            faults=cfg.digitizer_faults,
        )
        try:
            self.relay_board.start()
            self.digitizer.start()
        except BaseException:
            self.stop()
            raise

    @property
    def serial_port(self) -> str:
        """The digitizer's pty path."""
        return self.digitizer.port

    @property
    def modbus_address(self) -> tuple[str, int] | None:
        """(host, port) of the relay board (None when it speaks RTU)."""
        return self.relay_board.address if self.relay_board.transport == "tcp" else None

    @property
    def modbus_serial_port(self) -> str | None:
        """The relay board's RTU pty path (None when it speaks TCP)."""
        return self.relay_board.serial_port if self.relay_board.transport == "rtu" else None

    def endpoints(self) -> dict[str, Any]:
        """Keyword arguments for drivers.config.LabConfig.with_endpoints."""
        return {
            "serial_port": self.serial_port,
            "modbus_address": self.modbus_address,
            "modbus_serial_port": self.modbus_serial_port,
            "drop_folder": self.drop_folder,
        }

    def stop(self) -> None:
        """Stop both devices; a drop folder the lab made itself is removed."""
        self.digitizer.stop()
        self.relay_board.stop()
        if self._own_drop:
            shutil.rmtree(self.drop_folder, ignore_errors=True)

    def __enter__(self) -> SimLab:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()


def main(
    argv: Sequence[str] | None = None,
    render_range: RenderRange | None = None,
    render_texture: RenderTexture | None = None,
) -> int:
    """`refscan sim-lab --config configs/lab-sim.toml`: run the simulated lab until Ctrl-C."""
    parser = argparse.ArgumentParser(prog="refscan sim-lab", description="Run the simulated digitizer and relay board.")
    parser.add_argument("--config", default="configs/lab-sim.toml", help="lab TOML file (default: %(default)s)")
    args = parser.parse_args(argv)
    try:
        config = load_sim_config(args.config)
        lab = SimLab(config, render_range, render_texture)
    except ValueError as exc:
        print(f"refscan sim-lab: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    with lab:
        try:
            print(f"digitizer serial port: {lab.serial_port}")
            if lab.modbus_address is not None:
                host, port = lab.modbus_address
                print(f"relay board modbus tcp: {host}:{port}")
            else:
                print(f"relay board modbus rtu: {lab.modbus_serial_port}")
            print(f"drop folder: {lab.drop_folder}")
            print("running; Ctrl-C stops", flush=True)
            while True:
                time.sleep(0.5)
        except KeyboardInterrupt:
            print("stopping", flush=True)
    return 0
