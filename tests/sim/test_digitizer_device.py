"""The simulated digitizer on a real pty, driven by a plain pyserial client speaking docs/digitizer-protocol.md."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import OpenEXR
import pytest
import serial

from sim.digitizer_device import DigitizerDevice
from sim.relay_board import LampState, Trigger

MAPPING = tuple((1, c) for c in range(30)) + tuple((2, c) for c in range(30))


def line(payload: str) -> bytes:
    """Frame a payload independently of the code under test."""
    x = 0
    for b in payload.encode():
        x ^= b
    return f"{payload}*{x:02X}\n".encode()


class Client:
    """A bare pyserial client."""

    def __init__(self, port: str) -> None:
        self.ser = serial.Serial(port, 115200, timeout=2)

    def send_raw(self, data: bytes) -> None:
        self.ser.write(data)

    def ask(self, payload: str) -> str:
        self.ser.write(line(payload))
        return self.read()

    def read(self) -> str:
        raw = self.ser.readline()
        assert raw.endswith(b"\n"), f"timeout, got {raw!r}"
        payload, _, hh = raw[:-1].decode().rpartition("*")
        assert line(payload) == raw, f"bad checksum from device: {raw!r}"
        return payload

    def read_until(self, prefix: str) -> list[str]:
        lines = []
        while not (lines and lines[-1].startswith(prefix)):
            lines.append(self.read())
        return lines


@pytest.fixture
def lamps() -> LampState:
    return LampState(MAPPING, 32)


@pytest.fixture
def device(tmp_path: Path, lamps: LampState) -> Iterator[DigitizerDevice]:
    def texture(on: frozenset[int]) -> np.ndarray:
        image = np.zeros((2, 60, 3), np.float32)
        image[:, sorted(on), 1] = 0.5
        return image

    dev = DigitizerDevice(tmp_path / "drop", lambda: np.full((2, 60), 0.12, np.float32), texture, lamps,
                          scan_seconds=0.1, progress_steps=4, home_seconds=0.01)
    with dev:
        yield dev


@pytest.fixture
def client(device: DigitizerDevice) -> Iterator[Client]:
    c = Client(device.port)
    yield c
    c.ser.close()


def test_identify_status_home_and_errors(client: Client) -> None:
    assert client.ask("IDN?") == "IDN refscan,CW3030RGB-SIM,SIM0001,1.0"
    assert client.ask("STAT?") == "STAT IDLE 0"
    assert client.ask("HOME") == "OK HOME"
    assert client.ask("FOO 1") == "ERR 20 FOO unknown command"
    assert client.ask("SCAN COLOUR").startswith("ERR 21 SCAN")
    assert client.ask("DONE? 3") == "ERR 40 DONE? unknown scan 3"
    assert client.ask("ABORT") == "OK ABORT"
    client.send_raw(b"STAT?*00\n")
    assert client.read() == "ERR 10 - bad checksum"
    client.send_raw(b"STAT?\r\n")
    assert client.read() == "ERR 11 - malformed line"


def test_range_scan_conversation_and_atomic_exr(device: DigitizerDevice, client: Client) -> None:
    assert client.ask("SCAN RANGE") == "ACK 1 RANGE"
    lines = client.read_until("DONE")
    assert lines[:-1] == ["PROG 1 0", "PROG 1 25", "PROG 1 50", "PROG 1 75", "PROG 1 100"]
    assert lines[-1] == "DONE 1 scan_000001_range.exr"
    path = device.drop_folder / "scan_000001_range.exr"
    with OpenEXR.File(str(path)) as exr:
        assert list(exr.channels()) == ["r"]
        np.testing.assert_array_equal(exr.channels()["r"].pixels, np.full((2, 60), 0.12, np.float32))
        assert exr.header()["scan_id"] == 1 and exr.header()["kind"] == "range"
    assert [p.name for p in device.drop_folder.iterdir()] == ["scan_000001_range.exr"]
    assert client.ask("STAT?") == "STAT IDLE 1"
    assert client.ask("DONE? 1") == "DONE 1 scan_000001_range.exr"


def test_texture_scan_renders_the_lamps_on(device: DigitizerDevice, lamps: LampState, client: Client) -> None:
    lamps.set_lamp(2, True)
    lamps.set_lamp(58, True)
    client.ask("SCAN TEXTURE")
    relative = client.read_until("DONE")[-1].split()[2]
    with OpenEXR.File(str(device.drop_folder / relative)) as exr:
        rgb = exr.channels()["RGB"].pixels
    assert rgb.shape == (2, 60, 3) and np.flatnonzero(rgb[0, :, 1]).tolist() == [2, 58]


def test_busy_while_scanning_and_abort(device: DigitizerDevice, client: Client) -> None:
    device.scan_seconds = 5.0
    assert client.ask("SCAN RANGE") == "ACK 1 RANGE"
    assert client.read() == "PROG 1 0"
    assert client.ask("STAT?") == "STAT BUSY 1 RANGE 0"
    assert client.ask("SCAN TEXTURE") == "ERR 30 SCAN busy: scan 1 running"
    assert client.ask("HOME").startswith("ERR 30 HOME")
    assert client.ask("ABORT") == "OK ABORT 1"
    time.sleep(0.3)
    assert client.ask("STAT?") == "STAT IDLE 0"
    assert not list(device.drop_folder.iterdir())


def test_hardware_fault_enters_error_state_until_clear(device: DigitizerDevice, client: Client) -> None:
    device.faults.hardware_fault = Trigger(times=1)
    client.ask("SCAN RANGE")
    assert client.read_until("ERR")[-1].startswith("ERR 50 SCAN hardware fault")
    assert client.ask("STAT?") == "STAT ERROR 50"
    assert client.ask("SCAN RANGE").startswith("ERR 31 SCAN")
    assert client.ask("CLEAR") == "OK CLEAR"
    assert client.ask("STAT?") == "STAT IDLE 0"


def test_failing_render_hook_is_a_grabber_fault(tmp_path: Path) -> None:
    def broken() -> np.ndarray:
        raise RuntimeError("no scene")

    with DigitizerDevice(tmp_path, broken, lambda lamps: np.zeros((2, 2, 3)), scan_seconds=0.02) as dev:
        c = Client(dev.port)
        c.ask("SCAN RANGE")
        assert "ERR 51 SCAN frame grabber: RuntimeError: no scene" == c.read_until("ERR")[-1]
        c.ser.close()


def test_reply_faults(device: DigitizerDevice, client: Client) -> None:
    device.faults.drop_reply = Trigger(times=1, match="IDN?")
    device.faults.corrupt_reply = Trigger(times=1, match="STAT?")
    client.ser.timeout = 0.2
    client.ser.write(line("IDN?"))
    assert client.ser.readline() == b""
    client.ser.write(line("STAT?"))
    raw = client.ser.readline()
    payload = raw[:-1].decode().rpartition("*")[0]
    assert raw != line(payload)  # checksum no longer matches
    client.ser.timeout = 2
    device.faults.busy = Trigger(times=1, match="HOME")
    assert client.ask("HOME") == "ERR 30 HOME busy"
    device.faults.corrupt_command = Trigger(times=1)
    assert client.ask("IDN?") == "ERR 10 - bad checksum"


def test_truncated_and_late_files(device: DigitizerDevice, client: Client) -> None:
    device.faults.file_truncated = Trigger(times=1)
    client.ask("SCAN RANGE")
    client.read_until("DONE")
    good = device.drop_folder / "scan_000001_range.exr"
    with pytest.raises(Exception):  # noqa: B017 - OpenEXR raises RuntimeError or ValueError
        with OpenEXR.File(str(good)) as exr:
            _ = exr.channels()["r"].pixels
    device.faults.file_delay = 0.3
    device.faults.file_late = Trigger(times=1)
    client.ask("SCAN RANGE")
    done = client.read_until("DONE")[-1]
    late = device.drop_folder / done.split()[2]
    assert not late.exists()
    time.sleep(0.5)
    assert late.exists()


def test_disconnect_mid_scan_hangs_up(device: DigitizerDevice, client: Client) -> None:
    device.faults.disconnect_mid_scan = Trigger(times=1)
    client.ask("SCAN RANGE")
    with pytest.raises(serial.SerialException):
        for _ in range(20):
            client.ser.readline()
    assert not device.connected
