"""Abort and close in mid-capture leave every coil off; injected device faults appear as readable messages."""

from __future__ import annotations

from pathlib import Path

from labkit import lamps_on_the_wire
from PySide6.QtCore import Qt

from app.session.store import Session
from sim.relay_board import Trigger

SIZE = 32
SLOW = {"scan_seconds": 0.3, "progress_steps": 3}


def click(qtbot, button) -> None:
    """Click an enabled button."""
    assert button.isEnabled(), button.text()
    qtbot.mouseClick(button, Qt.MouseButton.LeftButton)


def connect_and_create(qtbot, w, idle, folder: Path) -> None:
    """Connect and start a new 32 x 32 session."""
    click(qtbot, w.views.devices.connect_button)
    idle(w)
    assert w.controller.link is not None, w.views.messages.text
    p = w.views.session
    p.rows_spin.setValue(SIZE)
    p.cols_spin.setValue(SIZE)
    p.out_edit.setText(str(folder))
    click(qtbot, p.new_button)
    idle(w)


def start_capture(qtbot, w, idle, folder: Path) -> None:
    """Connect, new session, range scan, plan, then start the capture (returns while it runs)."""
    connect_and_create(qtbot, w, idle, folder)
    click(qtbot, w.views.range.scan_button)
    idle(w)
    click(qtbot, w.views.plan.plan_button)
    idle(w)
    click(qtbot, w.views.capture.capture_button)


def test_abort_button_mid_capture_leaves_every_coil_off(qtbot, make_lab, make_window, idle, tmp_path):
    w = make_window(make_lab(sim=SLOW))
    start_capture(qtbot, w, idle, tmp_path / "s")
    qtbot.waitUntil(lambda: w.views.capture.thumbs.count() >= 2, timeout=30000)
    click(qtbot, w.abort_button)
    idle(w)
    assert w.controller.link.lamps_on() == []                       # read back over Modbus by drivers.LampBank
    s = Session.open(tmp_path / "s")
    assert 2 <= len(s.captured_lamps()) < len(s.plan)
    assert "aborted" in w.views.capture.log_view.toPlainText()
    assert "all lamps read back off" in w.views.messages.text       # the last of the abort's two notices
    assert any(r["event"] == "acquisition_aborted" for r in s.read_log())
    assert w.views.capture.capture_button.isEnabled()               # Capture resumes from here


def test_closing_the_window_mid_capture_aborts_with_every_coil_off(qtbot, external_lab, make_window, idle,
                                                                   tmp_path):
    lab, lab_toml = external_lab
    w = make_window(lab_toml)
    start_capture(qtbot, w, idle, tmp_path / "s")
    qtbot.waitUntil(lambda: bool(lab.lamp_state.lamps_on()), timeout=30000)   # a lamp is lit, a scan runs
    w.close()
    assert lab.lamp_state.lamps_on() == frozenset()                 # the relay board's own coils
    s = Session.open(tmp_path / "s")
    assert len(s.captured_lamps()) < len(s.plan)
    assert s.read_log()[-1]["event"] == "acquisition_aborted"


def test_digitizer_fault_during_capture_is_shown_with_device_and_step(qtbot, make_lab, make_window, idle, tmp_path):
    fault = {"hardware_fault": {"times": -1, "match": "TEXTURE"}, "fault_at_percent": 50}
    w = make_window(make_lab(faults={"digitizer": fault}))
    start_capture(qtbot, w, idle, tmp_path / "s")
    idle(w)
    text = w.views.messages.text
    assert w.views.messages.kind == "error"
    assert "digitizer" in text and "capture lamp" in text and "hardware fault" in text, text
    assert "FAULT" in w.views.capture.log_view.toPlainText()
    assert w.controller.link.lamps_on() == []
    assert w.views.devices.table.item(0, 2).text().startswith("fault 50")


def test_stuck_relay_at_connect_is_shown_and_nothing_stays_connected(qtbot, make_lab, make_window, idle):
    w = make_window(make_lab(faults={"relay": {"stuck_on": [7]}}))
    click(qtbot, w.views.devices.connect_button)
    idle(w)
    text = w.views.messages.text
    assert "lamp bank" in text and "lamp 7" in text and "reads on" in text, text
    assert w.controller.link is None
    assert w.views.devices.connect_button.isEnabled()


def test_relay_welding_on_mid_capture_is_shown_naming_the_lamp_still_on(qtbot, external_lab, make_window, idle,
                                                                       tmp_path):
    lab, lab_toml = external_lab
    w = make_window(lab_toml)
    start_capture(qtbot, w, idle, tmp_path / "s")
    qtbot.waitUntil(lambda: w.views.capture.thumbs.count() >= 1, timeout=30000)
    lab.relay_board.stick(40, True)
    idle(w)
    text = w.views.messages.text
    assert lamps_on_the_wire(lab) == [40]                            # the test's own Modbus client
    assert w.views.messages.kind == "error" and "LAMPS STILL ON: lamp 40 read back on" in text, text
    assert "cut the lamp power" in text and "read back off" not in text
    lab.relay_board.stick(40, None)


def test_modbus_refusing_every_write_while_a_lamp_is_lit_is_shown_naming_it(qtbot, external_lab, make_window, idle,
                                                                           tmp_path):
    lab, lab_toml = external_lab
    w = make_window(lab_toml)
    start_capture(qtbot, w, idle, tmp_path / "s")
    qtbot.waitUntil(lambda: bool(lab.lamp_state.lamps_on()), timeout=30000)
    lab.relay_board.faults.exception = Trigger(times=-1, match="write")
    idle(w)
    on = lamps_on_the_wire(lab)
    text = w.views.messages.text
    assert len(on) == 1 and w.views.messages.kind == "error"
    assert f"LAMPS STILL ON: lamp {on[0]} read back on" in text, text
    lab.relay_board.faults.exception = Trigger()
