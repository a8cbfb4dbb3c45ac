"""A whole simulated session through the GUI's own buttons, and a recorded session opened and re-estimated."""

from __future__ import annotations

import json

import numpy as np
from PySide6.QtCore import Qt

from app.acquisition.simulate import SimOptions, simulate_session
from app.session.store import Session
from estimation.core.rig import RigConfig

SIZE = 32


def click(qtbot, button) -> None:
    """Click an enabled button."""
    assert button.isEnabled(), button.text()
    qtbot.mouseClick(button, Qt.MouseButton.LeftButton)


def connect(qtbot, w, idle) -> None:
    """Connect to the lab whose TOML the window was started with (the simulated lab starts in-process)."""
    click(qtbot, w.views.devices.connect_button)
    idle(w)
    assert w.controller.link is not None, w.views.messages.text


def new_session(qtbot, w, idle, folder) -> None:
    """Fill in the new-session form (32 x 32) and create it."""
    p = w.views.session
    p.object_edit.setText("duck")
    p.rows_spin.setValue(SIZE)
    p.cols_spin.setValue(SIZE)
    p.out_edit.setText(str(folder))
    click(qtbot, p.new_button)
    idle(w)


def test_full_simulated_session_through_the_buttons(qtbot, make_lab, make_window, idle, tmp_path):
    w = make_window(make_lab())
    connect(qtbot, w, idle)
    assert [r.name for r in w.controller.link.rows()] == ["digitizer", "lamp bank", "simulated lab"]
    assert w.views.devices.table.item(0, 1).text().startswith("refscan CW3030RGB-SIM")
    new_session(qtbot, w, idle, tmp_path / "s")
    assert not w.views.session.step_done("range scan")

    click(qtbot, w.views.range.scan_button)
    idle(w)
    assert w.views.session.step_done("range scan")
    assert "pixels see the object" in w.views.range.status.text()

    click(qtbot, w.views.plan.plan_button)
    idle(w)
    planned = Session.open(tmp_path / "s").plan
    assert planned and w.views.session.step_done("plan")
    assert "Table 1 row" in w.views.plan.table1.text()

    click(qtbot, w.views.capture.capture_button)
    idle(w)
    assert Session.open(tmp_path / "s").captured_lamps() == sorted(planned)
    assert w.views.session.step_done("captures")
    assert w.views.capture.overall_bar.value() == len(planned)
    assert w.views.capture.thumbs.count() == min(12, len(planned))

    w.views.estimate.checks["local"].setChecked(True)
    click(qtbot, w.views.estimate.run_button)
    idle(w)
    assert w.views.session.step_done("estimates"), w.views.messages.text
    assert w.views.estimate.table.item(0, 0).text() == "local"
    assert "estimated" in w.views.results.summary.text()
    qtbot.waitUntil(lambda: w.views.relight.pane.image is not None, timeout=10000)
    assert w.controller.link.lamps_on() == []
    assert w.views.messages.kind != "error", w.views.messages.text


def test_recorded_session_opens_where_it_stands_and_re_estimates(qtbot, make_window, idle, tmp_path):
    s = simulate_session(tmp_path / "rec", "sphere", [0, 5, 17, 29, 41], RigConfig(n_rows=SIZE, n_cols=SIZE),
                         SimOptions(spp=1, bounces=0, noise="none", seed=2))
    s.set_plan([0, 5, 17, 29, 41, 53])          # one planned lamp still to capture
    w = make_window()
    w.views.session.open_edit.setText(str(s.path))
    click(qtbot, w.views.session.open_button)
    idle(w)
    assert w.views.session.step_done("range scan") and w.views.session.step_done("plan")
    assert not w.views.session.step_done("captures")
    assert "5 of 6 captured" in w.views.session.checklist.item(2).text()
    assert w.views.session.next_label.text() == "next: capture"
    assert w.views.plan.grid.order == [0, 5, 17, 29, 41, 53]

    s.set_plan([0, 5, 17, 29, 41])
    w.controller.open_session(s.path)
    idle(w)
    click(qtbot, w.views.estimate.run_button)
    idle(w)
    report = json.loads((s.path / "results" / "local" / "report.json").read_text())
    assert report["lamps"] == [0, 5, 17, 29, 41]
    assert w.views.session.step_done("estimates")
    assert w.views.results.method_combo.currentText() == "local"
    assert float(w.views.estimate.table.item(0, 2).text()) == round(report["wall_s"]["total"], 2)
    assert np.isfinite(Session.open(s.path).read_results("local").params["rho_d"]).any()


def test_the_stages_of_a_run_stay_listed_after_it_ends(qtbot, make_window, idle, tmp_path):
    s = simulate_session(tmp_path / "rec", "sphere", [0, 5, 17, 29, 41], RigConfig(n_rows=SIZE, n_cols=SIZE),
                         SimOptions(spp=1, bounces=0, noise="none", seed=2))
    w = make_window()
    w.controller.open_session(s.path)
    idle(w)
    click(qtbot, w.views.estimate.run_button)
    idle(w)
    stages = w.views.estimate.stages
    lines = [stages.item(i).text().split(maxsplit=1)[1] for i in range(stages.count())]
    assert lines[:2] == ["observation geometry", "method local"] and lines[-1].startswith("done in "), lines


def test_a_damaged_capture_opens_as_not_done_and_the_capture_button_takes_it_again(qtbot, make_lab, make_window,
                                                                                   idle, tmp_path):
    w = make_window(make_lab())
    connect(qtbot, w, idle)
    new_session(qtbot, w, idle, tmp_path / "s")
    click(qtbot, w.views.capture.capture_button)           # range scan, plan and every capture
    idle(w)
    s = Session.open(tmp_path / "s", verify=True)
    lamp = s.captured_lamps()[0]
    file = tmp_path / "s" / s.capture_entry(lamp)["file"]
    data = bytearray(file.read_bytes())
    data[len(data) // 2] ^= 0xFF
    file.write_bytes(bytes(data))

    w.controller.open_session(tmp_path / "s")
    idle(w)
    assert not w.views.session.step_done("captures"), w.views.messages.text
    click(qtbot, w.views.capture.capture_button)
    idle(w)
    assert Session.open(tmp_path / "s", verify=True).pending_lamps() == []
    assert [p.name.split(".damaged-")[0] for p in file.parent.glob("*.damaged-*")] == [file.name]
    assert w.views.session.step_done("captures") and w.views.messages.kind != "error", w.views.messages.text


def test_a_session_created_in_the_gui_records_operator_notes_and_id(qtbot, make_lab, make_window, idle, tmp_path):
    w = make_window(make_lab())
    w.views.session.operator_edit.setText("Y. Abe")
    w.views.session.notes_edit.setPlainText("white glove\nturntable cleaned")
    new_session(qtbot, w, idle, tmp_path / "s")
    s = Session.open(tmp_path / "s", require_range=False)
    assert (s.operator, s.notes) == ("Y. Abe", "white glove\nturntable cleaned") and len(s.id) == 36
    assert "operator Y. Abe" in w.views.session.path_label.text()


def test_opened_sessions_and_connected_labs_are_remembered_for_the_next_window(qtbot, make_lab, make_window, idle,
                                                                                 tmp_path):
    lab = make_lab()
    s = simulate_session(tmp_path / "s", "sphere", [5, 29], RigConfig().with_size(SIZE, SIZE), SimOptions(spp=1))
    w = make_window(lab)
    connect(qtbot, w, idle)
    w.controller.open_session(s.path)
    idle(w)
    again = make_window()
    combo = again.views.session.recent_combo
    assert [combo.itemText(i) for i in range(1, combo.count())] == [str(s.path.resolve())]
    assert again.views.devices.recent_labs.itemText(1) == str(lab)
    combo.setCurrentIndex(1)
    combo.textActivated.emit(combo.currentText())
    idle(again)
    assert again.controller.session_path == s.path.resolve()


def test_keys_switch_views_and_press_the_action_buttons(qtbot, make_window, idle):
    w = make_window()
    w.activateWindow()
    qtbot.waitUntil(w.isActiveWindow, timeout=5000)                       # shortcuts act in the active window
    qtbot.keyClick(w, Qt.Key.Key_4, Qt.KeyboardModifier.ControlModifier)
    assert w.tabs.currentIndex() == 3                                      # Ctrl+4: the estimate view
    assert "[Ctrl+R]" in w.views.range.scan_button.toolTip()
    assert w.shortcuts["Ctrl+L"] is w.views.devices.connect_button
    qtbot.keyClick(w, Qt.Key.Key_L, Qt.KeyboardModifier.ControlModifier)  # Ctrl+L: connect to the lab
    idle(w)
    assert w.controller.link is not None, w.views.messages.text
