"""`refscan scan` tells the truth about the lamps: faults, a welded relay, SIGTERM / SIGHUP, drop folders.

The scan runs as its own process against `refscan sim-lab` running as another (labkit.sim_lab_process), so the
test reads the coils with its own Modbus client after the scan process has ended.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import subprocess
import threading
import time
import tomllib
from pathlib import Path

import pytest
from labkit import (
    ROOT,
    edited_lab_toml,
    lamps_on_the_wire,
    quick_lab_toml,
    quick_sim_config,
    refscan,
    sim_lab_process,
)

from app.acquisition.simulate import SimOptions
from app.acquisition.turntable import SimTurntable
from app.cli.main import main
from app.configs import rig_for
from app.session.store import toml_dumps
from sim.lab import SimLab

SIZE = ["--rows", 32, "--cols", 32]
TURNTABLE = ["--scene", "vase", *SIZE, "--seed", 7, "--spp", 2, "--bounces", 1]
FAULTS = {  # lasting relay faults that begin mid-capture in this 7-lamp session (or at connect)
    "connection dropped on every write after 12": {"drop_connection": {"times": -1, "after": 12, "match": "write"}},
    "modbus exception on every write after 20": {"exception": {"times": -1, "after": 20, "match": "write"}},
    "relay stuck on at connect": {"stuck_on": [17]},
}


def log_lines(session: Path) -> list[dict]:
    """The session's log records (none if there is no log yet)."""
    log = session / "log.jsonl"
    return [json.loads(line) for line in log.read_text().splitlines()] if log.is_file() else []


def wait_for(session: Path, event: str, count: int, proc: subprocess.Popen) -> None:
    """Until the scan's log shows `count` `event` lines."""
    deadline = time.monotonic() + 60
    while sum(r["event"] == event for r in _complete(session)) < count:
        assert proc.poll() is None, f"the scan ended before its {count}th {event}"
        assert time.monotonic() < deadline, f"no {count}th {event} within 60 s"
        time.sleep(0.005)


def _complete(session: Path) -> list[dict]:
    """The complete lines of a log that is being written."""
    log = session / "log.jsonl"
    out = []
    for line in (log.read_text().splitlines() if log.is_file() else []):
        try:
            out.append(json.loads(line))
        except ValueError:
            break
    return out


@pytest.fixture
def quick_toml(tmp_path: Path) -> Path:
    """The quick simulated lab's TOML."""
    return quick_lab_toml(tmp_path)


@pytest.mark.parametrize("name", FAULTS)
def test_lasting_relay_fault_names_each_lamp_still_on_never_off(quick_toml: Path, tmp_path: Path, name: str) -> None:
    lab = edited_lab_toml(quick_toml, tmp_path / "faulty.toml", relay_faults=FAULTS[name])
    with sim_lab_process(lab, tmp_path, *TURNTABLE) as running:
        done = subprocess.run(refscan("scan", "--lab", running.lab_toml, "--out", tmp_path / "s", *SIZE),
                              capture_output=True, text=True, timeout=120, cwd=ROOT)
        on = running.lamps_on()
    assert done.returncode == 1 and on, done.stderr  # the fault really left a lamp lit
    assert f"refscan: LAMPS STILL ON: lamp {on[0]} read back on" in done.stderr and "cut the lamp power" in done.stderr
    assert len(on) == 1 and "lamps are off" not in done.stderr and "read back off" not in done.stderr


def test_board_that_stops_answering_says_lamp_state_unknown(quick_toml: Path, tmp_path: Path) -> None:
    lab = edited_lab_toml(quick_toml, tmp_path / "silent.toml", relay_faults={"drop_reply": {"times": -1, "after": 9}})
    with sim_lab_process(lab, tmp_path, *TURNTABLE) as running:
        done = subprocess.run(refscan("scan", "--lab", running.lab_toml, "--out", tmp_path / "s", *SIZE),
                              capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 1 and "refscan: lamp state unknown: lamp bank (tcp 127.0.0.1:" in done.stderr
    assert "read back off" not in done.stderr and "lamps are off" not in done.stderr


def test_finished_scan_says_all_lamps_read_back_off(quick_toml: Path, tmp_path: Path) -> None:
    with sim_lab_process(quick_toml, tmp_path, *TURNTABLE) as running:
        done = subprocess.run(refscan("scan", "--lab", running.lab_toml, "--out", tmp_path / "s", *SIZE),
                              capture_output=True, text=True, timeout=120, cwd=ROOT)
        on = running.lamps_on()
    assert done.returncode == 0 and on == [] and done.stderr.splitlines()[-1] == "refscan: all lamps read back off"


def test_relay_welding_on_mid_session_is_named_by_the_cli(quick_toml: Path, tmp_path: Path) -> None:
    table = SimTurntable("vase", rig_for(None, 32, 32), SimOptions(spp=2, bounces=1, seed=7))
    with SimLab(quick_sim_config(tmp_path), table.range_image, table.texture) as lab:
        real = tmp_path / "real.toml"
        data = tomllib.loads(quick_toml.read_text())
        data["lamp_bank"].pop("profiles")
        del data["sim"]
        data["digitizer"].update(port=lab.serial_port, drop_folder=str(lab.drop_folder))
        data["lamp_bank"]["port"] = lab.modbus_address[1]
        real.write_text(toml_dumps(data))
        session = tmp_path / "s"

        def weld() -> None:
            while not any(r["event"] == "capture_stored" for r in _complete(session)):
                time.sleep(0.002)
            lab.relay_board.stick(40, True)

        threading.Thread(target=weld, daemon=True).start()
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            code = main(["scan", "--lab", str(real), "--out", str(session), *map(str, SIZE)])
        on = lamps_on_the_wire(lab)
        lab.relay_board.stick(40, None)
    assert code == 1 and on == [40]
    assert "refscan: LAMPS STILL ON: lamp 40 read back on" in err.getvalue() and "read back off" not in err.getvalue()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
def test_signal_while_a_lamp_is_lit_is_handled_like_ctrl_c(quick_toml: Path, tmp_path: Path,
                                                          sig: signal.Signals) -> None:
    lab = edited_lab_toml(quick_toml, tmp_path / "slow.toml", sim={"scan_seconds": 1.0})
    session = tmp_path / "s"
    with sim_lab_process(lab, tmp_path, *TURNTABLE) as running:
        proc = subprocess.Popen(refscan("scan", "--lab", running.lab_toml, "--out", session, *SIZE),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        try:
            wait_for(session, "lamp_on", 2, proc)
            lit = running.lamps_on()
            proc.send_signal(sig)
            _, err = proc.communicate(timeout=60)
        finally:
            proc.kill()
            proc.wait()
        on = running.lamps_on()
    assert len(lit) == 1 and on == []  # a lamp was lit when the signal came; none is after
    assert proc.returncode == 128 + sig
    assert f"refscan: scan interrupted ({sig.name})" in err and "refscan: all lamps read back off" in err
    last = log_lines(session)[-1]
    assert last["event"] == "acquisition_aborted" and last["error"] == f"interrupted ({sig.name})"
    assert last["lamps_read_back"] == {"known": True, "on": [], "error": ""}


# ------------------------------------------------------------------ the simulated lab's own drop folder


def _own_drop_lab(quick_toml: Path, tmp_path: Path) -> Path:
    """The quick lab with `drop_folder = ""`: the lab makes its own in the temporary folder."""
    lab = tmp_path / "own-drop.toml"
    lab.write_text(quick_toml.read_text().replace(f'drop_folder = "{tmp_path / "drop"}"', 'drop_folder = ""', 1))
    return lab


def _scan_until_stored(lab: Path, session: Path, tmp: Path) -> subprocess.Popen:
    """A scan in its own process with TMPDIR=tmp, once it has stored its first capture."""
    proc = subprocess.Popen(refscan("scan", "--lab", lab, "--out", session, *TURNTABLE), cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={**os.environ, "TMPDIR": str(tmp)})
    wait_for(session, "capture_stored", 1, proc)
    return proc


def test_sigterm_removes_the_drop_folder(quick_toml: Path, tmp_path: Path) -> None:
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    proc = _scan_until_stored(_own_drop_lab(quick_toml, tmp_path), tmp_path / "s", tmp)
    assert list(tmp.glob("refscan-drop-*"))  # the drop folder is there while the scan runs
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 128 + signal.SIGTERM
    assert list(tmp.glob("refscan-drop-*")) == []


def test_drop_folder_left_by_kill_9_is_removed_by_the_next_run(quick_toml: Path, tmp_path: Path) -> None:
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    proc = _scan_until_stored(_own_drop_lab(quick_toml, tmp_path), tmp_path / "s", tmp)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    (left,) = tmp.glob("refscan-drop-*")
    assert left.name.startswith(f"refscan-drop-{proc.pid}-") and any(left.iterdir())
    resumed = subprocess.run(refscan("scan", "--resume", tmp_path / "s"), capture_output=True, text=True,
                             timeout=120, cwd=ROOT, env={**os.environ, "TMPDIR": str(tmp)})
    assert resumed.returncode == 0, resumed.stderr
    assert list(tmp.glob("refscan-drop-*")) == []
