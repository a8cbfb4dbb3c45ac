"""Helpers for the acquisition and driver tests: a quick simulated lab on a real pty and loopback socket, coils read
back."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

from pymodbus.client import ModbusTcpClient

from drivers.config import LabConfig, load_lab_config
from sim.lab import SimLab, SimLabConfig, load_sim_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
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
    host, port = lab.modbus_address
    client = ModbusTcpClient(host, port=port, timeout=1, retries=0)
    assert client.connect()
    try:
        bits = {}
        for unit in lab.lamp_state.units:
            reply = client.read_coils(0, count=lab.config.board_coils, device_id=unit)
            assert not reply.isError(), reply
            bits[unit] = reply.bits
        return [lamp for lamp, (unit, coil) in enumerate(lab.config.mapping) if bits[unit][coil]]
    finally:
        client.close()
