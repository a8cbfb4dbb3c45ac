"""Run by test_gui_real_window.py inside Xvfb (QT_QPA_PLATFORM=xcb): a full simulated session through the buttons of a
real X window, and a screenshot of every view grabbed from the X server (REFSCAN_SCREENSHOTS names the folder)."""

from __future__ import annotations

import os
from pathlib import Path

from PySide6.QtGui import QGuiApplication, QImage
from test_gui_session import click, connect, new_session

from app.gui.main_window import VIEW_NAMES
from app.session.store import Session


def test_a_full_session_through_the_buttons_of_a_real_x_window(qtbot, make_lab, make_window, idle, tmp_path):
    assert QGuiApplication.platformName() == "xcb"                 # a real window on an X server, not offscreen
    out = Path(os.environ["REFSCAN_SCREENSHOTS"])
    w = make_window(make_lab())
    w.resize(1480, 940)
    qtbot.waitExposed(w)
    connect(qtbot, w, idle)
    size = int(os.environ.get("REFSCAN_TOUR_SIZE", "0"))            # the README's screenshots: a larger scan
    if size:
        w.views.session.object_edit.setText("duck")
        w.views.session.rows_spin.setValue(size)
        w.views.session.cols_spin.setValue(size)
        w.views.session.out_edit.setText(str(tmp_path / "s"))
        click(qtbot, w.views.session.new_button)
        idle(w)
    else:
        new_session(qtbot, w, idle, tmp_path / "s")
    for button in (w.views.range.scan_button, w.views.plan.plan_button, w.views.capture.capture_button):
        click(qtbot, button)
        idle(w)
    w.views.estimate.checks["local"].setChecked(True)
    click(qtbot, w.views.estimate.run_button)
    idle(w, timeout=600)
    assert Session.open(tmp_path / "s").results_methods() == ["local"], w.views.messages.text
    qtbot.waitUntil(lambda: w.views.relight.pane.image is not None, timeout=20000)
    for view in VIEW_NAMES:
        w.show_view(view)
        qtbot.wait(400)                                            # the X server repaints the tab
        shot = w.screen().grabWindow(w.winId()).toImage()
        assert shot.width() >= 1200 and shot.height() >= 800
        assert shot.save(str(out / f"gui-{view}.png"))
    assert w.controller.link.lamps_on() == []
    click(qtbot, w.abort_button)                                   # reachable in every state: here, idle
    idle(w)
    assert "all lamps read back off" in w.views.messages.text
    assert isinstance(QImage(str(out / "gui-results.png")), QImage)
