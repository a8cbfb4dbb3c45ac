"""Digitizer driver against the simulated device on a real pty: commands, scans, and every injected fault."""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable

import numpy as np
import OpenEXR
import pytest

from drivers.config import DigitizerConfig, LabConfig
from drivers.digitizer import Digitizer, Identity, ScanKind
from drivers.errors import (
    DeviceBusy,
    DeviceFault,
    DeviceTimeout,
    Disconnected,
    ImageError,
    ProtocolError,
)
from drivers.lamp_bank import LampBank
from sim.lab import SimLab
from sim.relay_board import Trigger


def channels(path) -> dict[str, np.ndarray]:
    """All channels of an EXR file."""
    with OpenEXR.File(str(path)) as exr:
        return {name: np.array(ch.pixels) for name, ch in exr.channels().items()}


def count(lab: SimLab, command: str) -> int:
    """How many times the device received a command."""
    return sum(1 for c in lab.digitizer.commands if c == command)


def test_identify_status_home(digitizer: Digitizer) -> None:
    assert digitizer.identify() == Identity("refscan", "CW3030RGB-SIM", "SIM0001", "1.0")
    status = digitizer.status()
    assert (status.state, status.last_id) == ("IDLE", 0)
    digitizer.home()
    assert digitizer.abort() is None


def test_range_scan_reports_progress_and_drops_r_channel(lab: SimLab, digitizer: Digitizer) -> None:
    seen: list[int] = []
    path = digitizer.scan("range", progress=seen.append)
    assert path.parent == lab.drop_folder and path.is_file()
    assert seen[0] == 0 and seen[-1] == 100 and seen == sorted(seen)
    data = channels(path)
    assert list(data) == ["r"] and data["r"].dtype == np.float32
    np.testing.assert_array_equal(data["r"], np.linspace(0.05, 0.15, 240, dtype=np.float32).reshape(4, 60))
    assert digitizer.status().last_id == 1
    assert not list(lab.drop_folder.glob(".*"))  # no temporary file left behind


def test_texture_scan_sees_exactly_the_lamps_whose_coils_are_on(
    lab: SimLab, digitizer: Digitizer, bank: LampBank
) -> None:
    bank.set_only([3, 47])
    path = digitizer.scan(ScanKind.TEXTURE)
    rgb = channels(path)["RGB"]
    assert rgb.shape == (4, 60, 3)
    assert np.flatnonzero(rgb[0, :, 0]).tolist() == [3, 47]
    with OpenEXR.File(str(path), header_only=True) as exr:
        assert exr.header()["lamps"] == "[3, 47]"


def test_unknown_scan_kind_is_rejected_before_sending(lab: SimLab, digitizer: Digitizer) -> None:
    with pytest.raises(ValueError, match="range"):
        digitizer.scan("colour")
    assert list(lab.digitizer.commands) == []


def test_checksum_mismatch_is_detected(lab: SimLab, lab_config: LabConfig) -> None:
    lab.digitizer.faults.corrupt_reply = Trigger(times=-1, match="STAT?")
    with Digitizer(lab_config.digitizer) as dig, pytest.raises(ProtocolError) as err:
        dig.status()
    assert "checksum" in str(err.value) and "digitizer" in str(err.value) and err.value.step == "status"
    assert count(lab, "STAT?") == lab_config.digitizer.retries + 1


def test_garbled_reply_once_is_retried_and_logged(
    lab: SimLab, digitizer: Digitizer, caplog: pytest.LogCaptureFixture
) -> None:
    lab.digitizer.faults.corrupt_reply = Trigger(times=1, match="IDN?")
    with caplog.at_level(logging.WARNING, logger="drivers.digitizer"):
        assert digitizer.identify().model == "CW3030RGB-SIM"
    assert "retry 1/2" in caplog.text and "checksum" in caplog.text


def test_dropped_reply_is_retried(lab: SimLab, digitizer: Digitizer, caplog: pytest.LogCaptureFixture) -> None:
    lab.digitizer.faults.drop_reply = Trigger(times=1, match="IDN?")
    with caplog.at_level(logging.WARNING, logger="drivers.digitizer"):
        digitizer.identify()
    assert count(lab, "IDN?") == 2 and "retry 1/2" in caplog.text


def test_reply_delayed_past_timeout_is_retried_and_the_late_line_discarded(
    lab: SimLab, digitizer: Digitizer
) -> None:
    lab.digitizer.faults.delay_seconds = 0.3
    lab.digitizer.faults.delay_reply = Trigger(times=1, match="STAT?")
    assert digitizer.status().state == "IDLE"
    assert digitizer.identify().vendor == "refscan"  # not confused by the second, stale STAT line


def test_silent_device_becomes_timeout_naming_device_and_step(lab: SimLab, digitizer: Digitizer) -> None:
    lab.digitizer.faults.drop_reply = Trigger(times=-1, match="IDN?")
    with pytest.raises(DeviceTimeout) as err:
        digitizer.identify()
    assert str(err.value).startswith(f"digitizer ({lab.serial_port}): identify:")
    assert count(lab, "IDN?") == 3


def test_lost_ack_never_triggers_a_second_scan(lab: SimLab, digitizer: Digitizer) -> None:
    lab.digitizer.faults.drop_reply = Trigger(times=1, match="SCAN")
    assert digitizer.scan("range").name == "scan_000001_range.exr"
    assert lab.digitizer.scans_started == 1 and count(lab, "SCAN RANGE") == 1


def test_lost_ack_and_progress_resolved_by_stat(lab: SimLab, digitizer: Digitizer) -> None:
    lab.digitizer.faults.drop_reply = Trigger(times=1, match="SCAN")
    lab.digitizer.faults.corrupt_reply = Trigger(times=-1, match="PROG")
    path = digitizer.scan("range")
    assert path.is_file() and lab.digitizer.scans_started == 1 and count(lab, "STAT?") >= 2


def test_garbled_ack_never_triggers_a_second_scan(lab: SimLab, digitizer: Digitizer) -> None:
    lab.digitizer.faults.corrupt_reply = Trigger(times=1, match="SCAN")
    digitizer.scan("texture")
    assert lab.digitizer.scans_started == 1 and count(lab, "SCAN TEXTURE") == 1


def test_ack_delayed_past_timeout_never_triggers_a_second_scan(lab: SimLab, digitizer: Digitizer) -> None:
    lab.digitizer.faults.delay_seconds = 0.4
    lab.digitizer.faults.delay_reply = Trigger(times=1, match="SCAN")
    digitizer.scan("range")
    assert lab.digitizer.scans_started == 1 and count(lab, "SCAN RANGE") == 1


def test_lost_done_is_recovered_by_query(lab: SimLab, digitizer: Digitizer) -> None:
    lab.digitizer.faults.drop_reply = Trigger(times=1, match="DONE")
    assert digitizer.scan("range").is_file()
    assert "DONE? 1" in lab.digitizer.commands and lab.digitizer.scans_started == 1


def test_garbled_done_is_recovered_by_query(lab: SimLab, digitizer: Digitizer) -> None:
    lab.digitizer.faults.corrupt_reply = Trigger(times=1, match="DONE")
    assert digitizer.scan("range").is_file()
    assert "DONE? 1" in lab.digitizer.commands


def test_scan_garbled_on_the_way_is_resent_after_err_10(
    lab: SimLab, digitizer: Digitizer, caplog: pytest.LogCaptureFixture
) -> None:
    lab.digitizer.faults.corrupt_command = Trigger(times=1, match="SCAN")
    with caplog.at_level(logging.WARNING, logger="drivers.digitizer"):
        digitizer.scan("range")
    assert count(lab, "SCAN RANGE") == 2 and lab.digitizer.scans_started == 1
    assert "SCAN not accepted (ERR 10" in caplog.text


def test_busy_device_is_retried_then_scans(lab: SimLab, digitizer: Digitizer) -> None:
    lab.digitizer.faults.busy = Trigger(times=2, match="SCAN")
    digitizer.scan("range")
    assert count(lab, "SCAN RANGE") == 3 and lab.digitizer.scans_started == 1


def test_always_busy_becomes_device_busy_with_lamps_off(
    lab: SimLab, lab_config: LabConfig, wire_lamps: Callable[[], list[int]]
) -> None:
    lab.digitizer.faults.busy = Trigger(times=-1, match="SCAN")
    with pytest.raises(DeviceBusy) as err:
        with LampBank(lab_config.lamp_bank) as bank, Digitizer(lab_config.digitizer) as dig:
            bank.set_only([12])
            dig.scan("texture")
    assert err.value.code == 30 and err.value.step == "texture scan"
    assert lab.digitizer.scans_started == 0 and count(lab, "SCAN TEXTURE") == 3
    assert wire_lamps() == []


def test_hardware_fault_mid_scan_is_device_fault_with_lamps_off(
    lab: SimLab, lab_config: LabConfig, wire_lamps: Callable[[], list[int]]
) -> None:
    lab.digitizer.faults.hardware_fault = Trigger(times=1)
    with pytest.raises(DeviceFault) as err:
        with LampBank(lab_config.lamp_bank) as bank, Digitizer(lab_config.digitizer) as dig:
            bank.set_only([5, 50])
            dig.scan("texture")
    assert err.value.code == 50 and "texture scan" in str(err.value) and "digitizer" in str(err.value)
    assert wire_lamps() == []
    with Digitizer(lab_config.digitizer) as dig:
        assert dig.status().code == 50
        with pytest.raises(DeviceFault, match="clear"):
            dig.scan("range")
        dig.clear()
        assert dig.status().state == "IDLE"
        assert dig.scan("range").is_file()


def test_disconnect_mid_scan_is_disconnected_with_lamps_off(
    lab: SimLab, lab_config: LabConfig, wire_lamps: Callable[[], list[int]]
) -> None:
    lab.digitizer.faults.disconnect_mid_scan = Trigger(times=1)
    with pytest.raises(Disconnected) as err:
        with LampBank(lab_config.lamp_bank) as bank, Digitizer(lab_config.digitizer) as dig:
            bank.set_only([0, 1, 2])
            dig.scan("texture")
    assert err.value.step == "texture scan" and lab.serial_port in str(err.value)
    assert wire_lamps() == [] and not lab.digitizer.connected


def test_late_file_within_the_timeout_is_waited_for(lab: SimLab, digitizer: Digitizer) -> None:
    lab.digitizer.faults.file_delay = 0.3
    lab.digitizer.faults.file_late = Trigger(times=1)
    t0 = time.monotonic()
    path = digitizer.scan("range")
    assert path.is_file() and time.monotonic() - t0 >= 0.3


def test_file_later_than_the_timeout_is_device_timeout_with_lamps_off(
    lab: SimLab, lab_config: LabConfig, wire_lamps: Callable[[], list[int]]
) -> None:
    lab.digitizer.faults.file_delay = 1.0
    lab.digitizer.faults.file_late = Trigger(times=1)
    dig_cfg = dataclasses.replace(lab_config.digitizer, image_timeout=0.3)
    with pytest.raises(DeviceTimeout) as err:
        with LampBank(lab_config.lamp_bank) as bank, Digitizer(dig_cfg) as dig:
            bank.on(9)
            dig.scan("texture")
    assert err.value.step == "texture scan: wait for image" and "scan_000001_texture.exr" in str(err.value)
    assert wire_lamps() == []


def test_truncated_file_is_image_error(lab: SimLab, digitizer: Digitizer) -> None:
    lab.digitizer.faults.file_truncated = Trigger(times=1)
    with pytest.raises(ImageError) as err:
        digitizer.scan("texture")
    assert err.value.step == "texture scan: check image" and "truncated" in str(err.value)


def test_scan_timeout_sends_abort(lab: SimLab, digitizer: Digitizer) -> None:
    with pytest.raises(DeviceTimeout, match="not done within"):
        digitizer.scan("range", timeout=0.05)
    assert "ABORT" in lab.digitizer.commands
    assert digitizer.status().state == "IDLE" and lab.digitizer.last_id == 0


def test_ctrl_c_in_progress_callback_aborts_and_lamps_go_off(
    lab: SimLab, lab_config: LabConfig, wire_lamps: Callable[[], list[int]]
) -> None:
    def interrupt(percent: int) -> None:
        if percent >= 40:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        with LampBank(lab_config.lamp_bank) as bank, Digitizer(lab_config.digitizer) as dig:
            bank.set_only([20])
            dig.scan("texture", progress=interrupt)
    assert "ABORT" in lab.digitizer.commands and lab.digitizer.last_id == 0
    assert wire_lamps() == []


def test_constructed_from_a_port_path(lab: SimLab) -> None:
    with Digitizer(DigitizerConfig(timeout=0.5), port=lab.serial_port) as dig:
        assert dig.config.port == lab.serial_port and dig.status().state == "IDLE"


def test_missing_port_is_disconnected_naming_it() -> None:
    with pytest.raises(Disconnected) as err:
        Digitizer(DigitizerConfig(port="/dev/ttyNOPE-refscan"))
    assert err.value.step == "open port" and "/dev/ttyNOPE-refscan" in str(err.value)


def test_scans_count_up_and_done_paths_stay_in_the_drop_folder(lab: SimLab, digitizer: Digitizer) -> None:
    names = [digitizer.scan(kind).name for kind in ("range", "texture")]
    assert names == ["scan_000001_range.exr", "scan_000002_texture.exr"]
    assert digitizer.status().last_id == 2
