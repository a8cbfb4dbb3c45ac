"""LampBank against the simulated relay board (a real pymodbus server) over TCP and over RTU on a pty pair."""

from __future__ import annotations

import dataclasses
import gc
import logging
import os
import socket
import subprocess
import sys
import textwrap
import time
import weakref
from collections.abc import Callable
from pathlib import Path

import pytest

from drivers.config import LampBankConfig, build_profile
from drivers.errors import ConfigError, DeviceFault, Disconnected, LampsNotOff, ReadbackMismatch
from drivers.lamp_bank import LampBank
from sim.lab import SimLab
from sim.relay_board import Trigger

ROOT = Path(__file__).resolve().parents[2]


def test_connect_switches_everything_off(lab: SimLab, lab_config) -> None:
    for lamp in (0, 31, 59):
        lab.lamp_state.set_lamp(lamp, True)
    with LampBank(lab_config.lamp_bank) as bank:
        assert lab.lamp_state.lamps_on() == frozenset()
        assert bank.read_states() == [False] * 60


def test_set_only_on_off_and_read_states(lab: SimLab, bank: LampBank, wire_lamps: Callable[[], list[int]]) -> None:
    bank.set_only([0, 29, 30, 59])
    assert wire_lamps() == [0, 29, 30, 59]
    assert lab.lamp_state.coils(1)[29] and lab.lamp_state.coils(2)[0] and lab.lamp_state.coils(2)[29]
    bank.set_only([7])
    assert wire_lamps() == [7]
    bank.on(40)
    bank.off(7)
    assert wire_lamps() == [40]
    assert [i for i, on in enumerate(bank.read_states()) if on] == [40]
    bank.all_off()
    assert wire_lamps() == []


def test_bad_lamp_numbers_are_refused_before_touching_the_bus(lab: SimLab, bank: LampBank) -> None:
    bank.set_only([1])
    before = lab.relay_board.operations
    for bad in ([60], [-1], ["3"], [True]):
        with pytest.raises(ValueError, match="0..59"):
            bank.set_only(bad)
    assert lab.relay_board.operations == before and lab.lamp_state.lamps_on() == {1}


def test_stuck_on_relay_is_detected_by_read_back(lab: SimLab, bank: LampBank) -> None:
    lab.relay_board.stick(7, True)
    with pytest.raises(ReadbackMismatch) as err:
        bank.set_only([1])
    e = err.value
    assert (e.lamp, e.unit, e.coil, e.expected, e.actual) == (7, 1, 7, False, True)
    assert "lamp 7 (unit 1 coil 7) reads on" in str(e) and e.step == "set only lamps [1]"
    assert lab.lamp_state.lamps_on() == {7}  # everything else was switched off
    with pytest.raises(LampsNotOff) as closing:
        bank.close()  # close() cannot pretend the welded relay is off
    assert closing.value.lamps.known and closing.value.lamps.lamps_on == (7,)
    lab.relay_board.stick(7, None)


def test_stuck_off_relay_is_detected_and_all_lamps_end_off(
    lab: SimLab, bank: LampBank, wire_lamps: Callable[[], list[int]]
) -> None:
    lab.relay_board.stick(33, False)
    with pytest.raises(ReadbackMismatch) as err:
        bank.set_only([2, 33])
    assert (err.value.lamp, err.value.unit, err.value.coil) == (33, 2, 3)
    assert wire_lamps() == []


def test_modbus_exception_is_device_fault_with_lamps_off(
    lab: SimLab, bank: LampBank, wire_lamps: Callable[[], list[int]]
) -> None:
    bank.on(4)
    lab.relay_board.faults.exception = Trigger(times=1, match="write")
    with pytest.raises(DeviceFault) as err:
        bank.set_only([4, 44])
    assert err.value.code == 4 and "device failure" in str(err.value) and "set only lamps [4, 44]" in str(err.value)
    assert wire_lamps() == []


def test_busy_exception_is_retried(lab: SimLab, bank: LampBank, caplog: pytest.LogCaptureFixture) -> None:
    lab.relay_board.faults.exception_code = 6
    lab.relay_board.faults.exception = Trigger(times=1, match="write")
    with caplog.at_level(logging.WARNING, logger="drivers.lamp_bank"):
        bank.set_only([10])
    assert lab.lamp_state.lamps_on() == {10} and "exception 6 (device busy)" in caplog.text


def test_reply_delayed_past_timeout_is_retried(
    lab: SimLab, bank: LampBank, caplog: pytest.LogCaptureFixture
) -> None:
    lab.relay_board.faults.delay_seconds = 0.4
    lab.relay_board.faults.delay_reply = Trigger(times=1, match="read")
    with caplog.at_level(logging.WARNING, logger="drivers.lamp_bank"):
        bank.set_only([11, 41])
    assert lab.lamp_state.lamps_on() == {11, 41} and "retry 1/2" in caplog.text
    bank.on(12)  # no stale reply confuses the next request
    assert lab.lamp_state.lamps_on() == {11, 12, 41}


def test_dropped_reply_is_retried(lab: SimLab, bank: LampBank) -> None:
    lab.relay_board.faults.drop_reply = Trigger(times=1, match="write")
    bank.on(5)
    assert lab.lamp_state.lamps_on() == {5}


def test_connection_dropped_after_n_operations_is_survived(
    lab: SimLab, bank: LampBank, caplog: pytest.LogCaptureFixture
) -> None:
    lab.relay_board.faults.drop_connection = Trigger(times=1, after=3)
    with caplog.at_level(logging.WARNING, logger="drivers.lamp_bank"):
        for lamp in range(4):
            bank.on(lamp)
    assert lab.lamp_state.lamps_on() == {0, 1, 2, 3} and "lost" in caplog.text


def test_connection_that_keeps_dropping_is_disconnected_with_lamps_off(
    lab: SimLab, bank: LampBank, wire_lamps: Callable[[], list[int]]
) -> None:
    bank.set_only([6, 36])
    lab.relay_board.faults.drop_connection = Trigger(times=bank.config.retries + 1, match="write")
    with pytest.raises(Disconnected) as err:
        bank.on(7)
    assert f"tcp 127.0.0.1:{lab.modbus_address[1]}" in str(err.value) and err.value.step == "switch on lamp 7"
    assert wire_lamps() == []


def test_refused_connection_names_host_and_port() -> None:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    bank = LampBank(LampBankConfig(host="127.0.0.1", port=port, timeout=0.2))
    with pytest.raises(Disconnected) as err:
        bank.connect()
    assert f"127.0.0.1:{port}" in str(err.value) and err.value.step == "connect"
    assert not bank.connected


def test_missing_serial_port_names_it() -> None:
    bank = LampBank(LampBankConfig(transport="rtu", serial_port="/dev/ttyNOPE-refscan", timeout=0.2))
    with pytest.raises(Disconnected, match="/dev/ttyNOPE-refscan"):
        bank.connect()


def test_port_zero_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="lamp_bank.port"):
        LampBank(LampBankConfig(port=0)).connect()


def test_close_switches_all_off_and_refuses_further_use(lab: SimLab, lab_config) -> None:
    bank = LampBank(lab_config.lamp_bank).connect()
    bank.set_only([15, 45])
    bank.close()
    assert lab.lamp_state.lamps_on() == frozenset()
    with pytest.raises(Disconnected, match="not connected"):
        bank.on(1)


def test_error_inside_with_switches_all_off_and_propagates(lab: SimLab, lab_config) -> None:
    with pytest.raises(RuntimeError, match="boom"):
        with LampBank(lab_config.lamp_bank) as bank:
            bank.set_only([1, 2, 3])
            raise RuntimeError("boom")
    assert lab.lamp_state.lamps_on() == frozenset()


def test_keyboard_interrupt_switches_all_off(lab: SimLab, lab_config) -> None:
    with pytest.raises(KeyboardInterrupt):
        with LampBank(lab_config.lamp_bank) as bank:
            bank.on(30)
            raise KeyboardInterrupt
    assert lab.lamp_state.lamps_on() == frozenset()


def test_close_failure_does_not_mask_the_original_error(lab: SimLab, lab_config) -> None:
    with pytest.raises(RuntimeError, match="original"):
        with LampBank(lab_config.lamp_bank) as bank:
            bank.on(3)
            lab.relay_board.stick(3, True)
            raise RuntimeError("original")


def test_watchdog_switches_a_lamp_off_after_max_on_time(lab: SimLab, make_lab_config) -> None:
    cfg = make_lab_config(lab, max_on_time=0.2)
    with LampBank(cfg.lamp_bank) as bank:
        bank.on(3)
        time.sleep(0.05)
        bank.on(4)
        assert lab.lamp_state.lamps_on() == {3, 4}
        deadline = time.monotonic() + 2
        while lab.lamp_state.lamps_on() and time.monotonic() < deadline:
            time.sleep(0.02)
        assert lab.lamp_state.lamps_on() == frozenset()
        assert bank.watchdog_trips == [3, 4]
        assert bank.read_states() == [False] * 60


def test_inter_frame_delay_paces_the_bus(lab: SimLab, make_lab_config) -> None:
    cfg = make_lab_config(lab, inter_frame_delay=0.03)
    with LampBank(cfg.lamp_bank) as bank:
        t0 = time.monotonic()
        bank.set_only([1, 31])  # 2 writes + 2 read-backs
        assert time.monotonic() - t0 >= 3 * 0.03


def test_bank_is_not_kept_alive_by_watchdog_or_atexit(lab: SimLab, lab_config) -> None:
    bank = LampBank(lab_config.lamp_bank).connect()
    ref = weakref.ref(bank)
    bank.close()
    del bank
    gc.collect()
    assert ref() is None
    forgotten = LampBank(lab_config.lamp_bank).connect()  # never closed: watchdog thread and atexit hold weakrefs
    ref = weakref.ref(forgotten)
    del forgotten
    gc.collect()
    assert ref() is None


def test_interpreter_exit_switches_all_off(lab: SimLab) -> None:
    host, port = lab.modbus_address
    script = textwrap.dedent(f"""
        from drivers.config import LampBankConfig
        from drivers.lamp_bank import LampBank
        bank = LampBank(LampBankConfig(host={host!r}, port={port}, timeout=0.5, max_on_time=0)).connect()
        bank.set_only([8, 38])
        print("on", flush=True)
        raise SystemExit(0)  # no close(): the atexit hook must switch the lamps off
    """)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=30, env=env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "on"
    assert lab.lamp_state.lamps_on() == frozenset()


def test_one_64ch_profile(make_sim_config, make_lab_config) -> None:
    with SimLab(make_sim_config(profile="one-64ch", mapping=())) as lab:
        cfg = make_lab_config(lab, profile=build_profile("one-64ch", {}))
        with LampBank(cfg.lamp_bank) as bank:
            bank.set_only([0, 59])
            assert lab.lamp_state.units == (1,)
            coils = lab.lamp_state.coils(1)
            assert [i for i, on in enumerate(coils) if on] == [0, 59]


def test_lamp_bank_over_rtu_on_a_pty_pair(make_sim_config, make_lab_config) -> None:
    with SimLab(make_sim_config(modbus_transport="rtu", baudrate=115200)) as lab:
        assert lab.modbus_address is None and lab.modbus_serial_port.startswith("/dev/")
        cfg = make_lab_config(lab, baudrate=115200)
        assert cfg.lamp_bank.transport == "rtu"
        with LampBank(cfg.lamp_bank) as bank:
            bank.set_only([0, 29, 30, 59])
            assert lab.lamp_state.lamps_on() == {0, 29, 30, 59}
            bank.off(29)
            assert [i for i, on in enumerate(bank.read_states()) if on] == [0, 30, 59]
            lab.relay_board.faults.drop_reply = Trigger(times=1, match="read")
            bank.on(1)  # a lost RTU reply is a timeout, retried
            lab.relay_board.stick(2, True)
            with pytest.raises(ReadbackMismatch) as err:
                bank.off(1)
            assert (err.value.lamp, err.value.unit, err.value.coil) == (2, 1, 2)
            assert f"rtu {lab.modbus_serial_port}" in str(err.value)
            lab.relay_board.stick(2, None)
        assert lab.lamp_state.lamps_on() == frozenset()  # close() switched the freed relay off


def test_dataclass_config_is_frozen(lab_config) -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        lab_config.lamp_bank.port = 1  # type: ignore[misc]


# ------------------------------------------------------------------ the final switch-off and read-back (shut_off)


def test_shut_off_switches_every_lamp_off_and_reads_them_back(
    lab: SimLab, bank: LampBank, wire_lamps: Callable[[], list[int]]
) -> None:
    bank.set_only([4, 44])
    readback = bank.shut_off()
    assert readback.all_off and readback.known and readback.error == "" and wire_lamps() == []
    assert bank.readback is readback


def test_shut_off_names_a_welded_lamp_as_still_on(
    lab: SimLab, bank: LampBank, wire_lamps: Callable[[], list[int]]
) -> None:
    bank.set_only([8, 40])
    lab.relay_board.stick(40, True)
    readback = bank.shut_off()
    assert readback.known and readback.lamps_on == (40,) == tuple(wire_lamps())
    assert "LAMPS STILL ON: lamp 40" in readback.summary() and "cut the lamp power" in readback.summary()
    lab.relay_board.stick(40, None)


def test_shut_off_with_every_write_refused_names_the_lamp_left_on(
    lab: SimLab, bank: LampBank, wire_lamps: Callable[[], list[int]]
) -> None:
    bank.on(12)
    lab.relay_board.faults.exception = Trigger(times=-1, match="write")
    readback = bank.shut_off()
    assert readback.lamps_on == (12,) == tuple(wire_lamps()) and "exception 4" in readback.error
    lab.relay_board.faults.exception = Trigger()


def test_shut_off_takes_one_fresh_connection_after_the_link_dropped(
    lab: SimLab, bank: LampBank, wire_lamps: Callable[[], list[int]]
) -> None:
    bank.on(3)  # unit 1; every try of unit 1's first switch-off write loses the connection
    lab.relay_board.faults.drop_connection = Trigger(times=bank.config.retries + 1, match="write")
    readback = bank.shut_off()
    assert readback.all_off and wire_lamps() == [] and "lost" in readback.error


def test_shut_off_of_a_board_that_never_answers_says_the_state_is_unknown(lab: SimLab, bank: LampBank) -> None:
    bank.on(30)
    lab.relay_board.faults.drop_reply = Trigger(times=-1)
    readback = bank.shut_off()
    assert not readback.known and not readback.all_off and "no valid reply" in readback.error
    assert readback.summary().startswith("lamp state unknown: lamp bank (tcp 127.0.0.1:")
    lab.relay_board.faults.drop_reply = Trigger()


def test_close_of_a_board_that_is_gone_raises_lamp_state_unknown(lab: SimLab, lab_config) -> None:
    bank = LampBank(lab_config.lamp_bank).connect()
    bank.on(2)
    lab.relay_board.stop()
    with pytest.raises(LampsNotOff) as err:
        bank.close()
    readback = err.value.lamps
    assert not readback.known and f"127.0.0.1:{lab.modbus_address[1]}" in readback.error
    assert "lamp state unknown" in str(err.value) and not bank.connected


def test_failed_connect_carries_the_read_back_of_its_switch_off(make_sim_config, make_lab_config) -> None:
    config = make_sim_config()
    config.relay_faults.stuck_on = {17}
    with SimLab(config) as lab, pytest.raises(ReadbackMismatch) as err:
        LampBank(make_lab_config(lab).lamp_bank).connect()
    assert err.value.lamps is not None and err.value.lamps.lamps_on == (17,)
