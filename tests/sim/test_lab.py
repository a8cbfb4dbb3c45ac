"""SimLab: both devices in one process, config parsing, the loopback rule, and the sim-lab CLI entry."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from drivers.config import build_profile, builtin_profiles, load_lab_config
from drivers.digitizer import Digitizer
from drivers.lamp_bank import LampBank
from sim.lab import LabConfigError, SimLab, load_sim_config, parse_sim_config
from sim.lab import builtin_profiles as sim_builtin_profiles
from sim.relay_board import BindRefused, Trigger

ROOT = Path(__file__).resolve().parents[2]
SIM_TOML = ROOT / "configs" / "lab-sim.toml"


def quick(tmp_path: Path, **overrides: object):
    """lab-sim.toml with a fast turn."""
    values: dict[str, object] = {"scan_seconds": 0.1, "progress_steps": 2, "drop_folder": str(tmp_path)}
    values.update(overrides)
    return dataclasses.replace(load_sim_config(SIM_TOML), **values)


def test_lab_sim_toml_has_every_fault_off() -> None:
    cfg = load_sim_config(SIM_TOML)
    assert (cfg.host, cfg.port, cfg.modbus_transport, cfg.allow_non_loopback) == ("127.0.0.1", 0, "tcp", False)
    for faults in (cfg.digitizer_faults, cfg.relay_faults):
        for f in dataclasses.fields(faults):
            value = getattr(faults, f.name)
            if isinstance(value, Trigger):
                assert value.times == 0, f.name
    assert cfg.relay_faults.stuck_on == set() == cfg.relay_faults.stuck_off


def test_sim_and_drivers_share_the_profile_mapping() -> None:
    assert sim_builtin_profiles() == builtin_profiles()
    for name in ("two-32ch", "one-64ch"):
        sim_cfg = dataclasses.replace(load_sim_config(SIM_TOML), profile=name, mapping=())
        assert sim_cfg.mapping == build_profile(name, {}).mapping
    assert load_sim_config(SIM_TOML).mapping == load_lab_config(SIM_TOML).lamp_bank.profile.mapping


def test_faults_parse_from_config() -> None:
    data = tomllib.loads(SIM_TOML.read_text())
    data["sim"]["faults"]["digitizer"]["drop_reply"] = {"times": 2, "after": 1, "match": "SCAN"}
    data["sim"]["faults"]["relay"]["stuck_on"] = [4]
    cfg = parse_sim_config(data)
    assert cfg.digitizer_faults.drop_reply == Trigger(times=2, after=1, match="SCAN")
    assert cfg.relay_faults.stuck_on == {4}


@pytest.mark.parametrize(
    ("patch", "key"),
    [
        ({"sim": {"scan_speed": 1}}, "sim.scan_speed"),
        ({"sim": {"scan_seconds": "slow"}}, "sim.scan_seconds"),
        ({"sim": {"faults": {"relay": {"stuck_on": [99]}}}}, "sim.faults.relay.stuck_on"),
        ({"sim": {"faults": {"relay": {"exception_code": 9}}}}, "sim.faults.relay.exception_code"),
        ({"sim": {"faults": {"digitizer": {"drop_reply": {"times": -5}}}}}, "sim.faults.digitizer.drop_reply.times"),
        ({"sim": {"faults": {"digitizer": {"smoke": {"times": 1}}}}}, "sim.faults.digitizer.smoke"),
        ({"lamp_bank": {"profile": "nope"}}, "lamp_bank.profile"),
        ({"sim": {"range_noise": -0.001}}, "sim.range_noise"),
    ],
)
def test_sim_config_errors_name_the_key(patch: dict, key: str) -> None:
    with pytest.raises(LabConfigError) as err:
        parse_sim_config(patch)
    assert f"config {key}" in str(err.value)


def test_range_noise_parses_from_config() -> None:
    assert parse_sim_config({"sim": {"range_noise": 0.0002}}).range_noise == 0.0002
    assert parse_sim_config({"sim": {}}).range_noise == 0.0


def test_lab_runs_both_devices_over_one_lamp_state(tmp_path: Path) -> None:
    with SimLab(quick(tmp_path)) as lab:
        assert Path(lab.serial_port).exists()
        host, port = lab.modbus_address
        assert host == "127.0.0.1" and port > 0 and lab.modbus_serial_port is None
        cfg = load_lab_config(SIM_TOML).with_endpoints(**lab.endpoints())
        with LampBank(cfg.lamp_bank) as bank, Digitizer(cfg.digitizer) as dig:
            bank.set_only([1, 2, 3])
            assert lab.lamp_state.lamps_on() == {1, 2, 3}
            path = dig.scan("texture")
            assert path.parent == tmp_path
    assert lab.lamp_state.lamps_on() == frozenset()
    assert path.exists()  # a drop folder given by the config is left alone


def test_temporary_drop_folder_is_removed_on_stop(tmp_path: Path) -> None:
    lab = SimLab(quick(tmp_path, drop_folder=""))
    folder = lab.drop_folder
    assert folder.is_dir() and folder != tmp_path
    lab.stop()
    assert not folder.exists()


def test_lab_refuses_a_non_loopback_bind_unless_told(tmp_path: Path) -> None:
    with pytest.raises(BindRefused, match="allow_non_loopback"):
        SimLab(quick(tmp_path, host="0.0.0.0"))
    data = tomllib.loads(SIM_TOML.read_text())
    data["lamp_bank"]["host"] = "192.168.1.50"
    with pytest.raises(BindRefused):
        SimLab(parse_sim_config(data))
    data["sim"]["allow_non_loopback"] = True
    assert parse_sim_config(data).allow_non_loopback is True  # explicit opt-in is accepted by the config


def test_rtu_lab(tmp_path: Path) -> None:
    with SimLab(quick(tmp_path, modbus_transport="rtu")) as lab:
        assert lab.modbus_address is None and Path(lab.modbus_serial_port).exists()


def test_main_prints_endpoints_and_stops_on_ctrl_c(tmp_path: Path) -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    code = "import sys; from sim.lab import main; sys.exit(main(sys.argv[1:]))"
    proc = subprocess.Popen([sys.executable, "-c", code, "--config", str(SIM_TOML)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path)
    try:
        lines = [proc.stdout.readline().strip() for _ in range(4)]
        assert lines[0].startswith("digitizer serial port: /dev/")
        assert lines[1].startswith("relay board modbus tcp: 127.0.0.1:")
        assert int(lines[1].rsplit(":", 1)[1]) > 0
        assert lines[3] == "running; Ctrl-C stops"
        assert Path(lines[0].split(": ", 1)[1]).exists()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=10)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert "stopping" in out


def test_main_reports_a_bad_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[lamp_bank]\nhost = "0.0.0.0"\n')
    from sim.lab import main

    assert main(["--config", str(bad)]) == 2
    assert "allow_non_loopback" in capsys.readouterr().err
