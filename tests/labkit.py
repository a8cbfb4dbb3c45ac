"""Helpers for the acquisition and driver tests: a quick simulated lab on a real pty and loopback socket, coils read
back."""

from __future__ import annotations

import contextlib
import dataclasses
import re
import signal
import subprocess
import sys
import tomllib
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from pymodbus.client import ModbusTcpClient

from app.session.store import toml_dumps
from drivers.config import LabConfig, load_lab_config
from sim.lab import SimLab, SimLabConfig, load_sim_config

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
LAB_SIM = CONFIGS / "lab-sim.toml"
QUICK_SIM = {"scan_seconds": 0.05, "progress_steps": 2, "home_seconds": 0.01}
QUICK_DIGITIZER = {"timeout": 0.2, "retries": 2, "retry_delay": 0.02, "progress_timeout": 0.4, "scan_timeout": 5.0,
                   "image_timeout": 1.0, "image_settle": 0.0, "home_timeout": 1.0}
QUICK_BANK = {"timeout": 0.2, "retries": 2, "inter_frame_delay": 0.001}


def quick_sim_config(tmp_path: Path, **overrides: object) -> SimLabConfig:
    """lab-sim.toml with a quick turn and a drop folder in tmp_path (and any other [sim] values)."""
    values = {**QUICK_SIM, "drop_folder": str(tmp_path / "drop"), **overrides}
    return dataclasses.replace(load_sim_config(LAB_SIM), **values)


def quick_lab_config(lab: SimLab, **bank: object) -> LabConfig:
    """lab-sim.toml's driver side pointed at `lab`, with short timeouts (and any other [lamp_bank] values)."""
    cfg = load_lab_config(LAB_SIM).with_endpoints(**lab.endpoints())
    return LabConfig(dataclasses.replace(cfg.digitizer, **QUICK_DIGITIZER),
                     dataclasses.replace(cfg.lamp_bank, **{**QUICK_BANK, **bank}))


def quick_lab_toml(tmp_path: Path) -> Path:
    """A copy of lab-sim.toml with the quick settings and a drop folder in tmp_path, for command-line scans."""
    text = LAB_SIM.read_text().replace('drop_folder = ""', f'drop_folder = "{tmp_path / "drop"}"', 1)
    table = None
    out = []
    for line in text.splitlines():
        if line.startswith("["):
            table = line.strip("[] ")
        key = line.split("=")[0].strip()
        values = {"digitizer": QUICK_DIGITIZER, "lamp_bank": QUICK_BANK, "sim": QUICK_SIM}.get(table or "", {})
        if key in values and "=" in line:
            line = f"{key} = {values[key]}"
        out.append(line)
    path = tmp_path / "lab-quick.toml"
    path.write_text("\n".join(out) + "\n")
    return path


def with_line(path: Path, table: str, line: str) -> Path:
    """The TOML file with one more line at the top of [table] (written next to it)."""
    text = re.sub(rf"^\[{re.escape(table)}\]$", f"[{table}]\n{line}", path.read_text(), count=1, flags=re.M)
    out = path.with_name(f"{path.stem}-edited.toml")
    out.write_text(text)
    return out


def lamps_on_the_wire(lab: SimLab) -> list[int]:
    """Lamps on, read back over Modbus by a separate plain pymodbus client."""
    return coils_on(lab.modbus_address, lab.config.mapping, lab.config.board_coils)


def coils_on(address: tuple[str, int], mapping: Sequence[tuple[int, int]], board_coils: int) -> list[int]:
    """Lamps whose coil reads on, read by a plain pymodbus client of the test's own (not the driver under test)."""
    host, port = address
    client = ModbusTcpClient(host, port=port, timeout=1, retries=0)
    assert client.connect()
    try:
        bits = {}
        for unit in dict.fromkeys(u for u, _ in mapping):
            reply = client.read_coils(0, count=board_coils, device_id=unit)
            assert not reply.isError(), reply
            bits[unit] = reply.bits
        return [lamp for lamp, (unit, coil) in enumerate(mapping) if bits[unit][coil]]
    finally:
        client.close()


def refscan(*args: object) -> list[str]:
    """The command line of one refscan run of this checkout in a fresh interpreter (run it with cwd=ROOT)."""
    return [sys.executable, "-m", "app.cli.main", *map(str, args)]


def edited_lab_toml(source: Path, out: Path, *, sim: dict[str, Any] | None = None,
                    relay_faults: dict[str, Any] | None = None) -> Path:
    """A copy of a simulated lab TOML with [sim] values and [sim.faults.relay] faults changed."""
    data = tomllib.loads(source.read_text())
    data["lamp_bank"].pop("profiles", None)   # = the built-in profiles (toml_dumps writes no arrays of tables)
    data["sim"].update(sim or {})
    data["sim"].setdefault("faults", {}).setdefault("relay", {}).update(relay_faults or {})
    out.write_text(toml_dumps(data))
    return out


@dataclasses.dataclass
class LabProcess:
    """`refscan sim-lab` running as a process of its own, and a lab TOML that drives it as real hardware."""

    proc: subprocess.Popen
    lab_toml: Path
    address: tuple[str, int]
    mapping: tuple[tuple[int, int], ...]
    board_coils: int

    def lamps_on(self) -> list[int]:
        """Lamps whose coil reads on, read by the test's own Modbus client."""
        return coils_on(self.address, self.mapping, self.board_coils)


@contextlib.contextmanager
def sim_lab_process(lab_toml: Path, workdir: Path, *args: object) -> Iterator[LabProcess]:
    """Start `refscan sim-lab --config lab_toml ARGS` and yield it once it serves; Ctrl-C and wait at the end."""
    proc = subprocess.Popen(refscan("sim-lab", "--config", lab_toml, *args), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        lines: list[str] = []
        while not lines or not lines[-1].startswith("running"):
            line = proc.stdout.readline()
            assert line, proc.stderr.read()
            lines.append(line.strip())
        found = dict(line.split(": ", 1) for line in lines if ": " in line)
        tty, (host, port) = found["digitizer serial port"], found["relay board modbus tcp"].rsplit(":", 1)
        data = tomllib.loads(lab_toml.read_text())
        data["lamp_bank"].pop("profiles", None)
        del data["sim"]
        data["digitizer"]["port"] = tty
        data["digitizer"]["drop_folder"] = found["drop folder"]
        data["lamp_bank"]["port"] = int(port)
        real = workdir / "lab-running.toml"
        real.write_text(toml_dumps(data))
        sim = load_sim_config(lab_toml)
        yield LabProcess(proc, real, (host, int(port)), sim.mapping, sim.board_coils)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=10)
    finally:
        proc.kill()
        proc.wait()
