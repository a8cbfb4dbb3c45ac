"""The plan view edits by clicking, the estimation view draws its events, the re-light view follows the light, the
screenshot command writes each view."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from PySide6.QtCore import Qt
from PySide6.QtGui import QImage

from app.cli.main import main
from app.gui.views.estimate_view import EstimateView
from app.methods.events import EstimationEvent, Stage
from app.methods.pipeline import METHODS, load_estimation_config
from app.session.store import Session
from estimation.core.states import ESTIMATED, diffuse_state


def opened(make_window, idle, path):
    """A window showing a recorded session."""
    w = make_window()
    w.controller.open_session(path)
    idle(w)
    return w


def estimate_view(qtbot) -> EstimateView:
    """An estimation view fed the events of a short method III run (two iterations)."""
    view = EstimateView(load_estimation_config(), list(METHODS))
    qtbot.addWidget(view)
    view.begin()
    for event in (EstimationEvent(Stage.METHOD, "method photon", 0.5, 1.25, "photon"),
                  EstimationEvent(Stage.ITERATION, "photon joint iteration 0: relative error 0.20000", 0.7, 2.5,
                                  "photon", 0, 0.2),
                  EstimationEvent(Stage.ITERATION, "photon joint iteration 1: relative error 0.10000", 0.95, 4.0,
                                  "photon", 1, 0.1)):
        view.on_progress(event)
    return view


def test_iteration_events_draw_the_live_curve(qtbot):
    view = estimate_view(qtbot)
    assert view.live_points == [{"iteration": 0, "error": 0.2, "elapsed_s": 2.5},
                                {"iteration": 1, "error": 0.1, "elapsed_s": 4.0}]


def test_each_event_is_a_stage_line_with_its_elapsed_time(qtbot):
    view = estimate_view(qtbot)
    lines = [view.stages.item(i).text() for i in range(view.stages.count())]
    assert lines == ["   1.25  method photon", "   2.50  photon joint iteration 0: relative error 0.20000",
                     "   4.00  photon joint iteration 1: relative error 0.10000"]


def test_the_progress_bar_shows_the_event_s_fraction_while_running(qtbot):
    view = estimate_view(qtbot)
    view.set_state(True, False)
    assert view.busy.maximum() == 1000 and view.busy.value() == 950


def test_clicking_a_lamp_adds_it_and_the_coverage_updates_until_saved(qtbot, make_window, idle, estimated_session):
    w = opened(make_window, idle, estimated_session)
    grid, view = w.views.plan.grid, w.views.plan
    recorded = Session.open(estimated_session).plan
    before = view.table1.text()
    extra = next(p for p in range(60) if p not in recorded)
    qtbot.mouseClick(grid, Qt.MouseButton.LeftButton, pos=grid.lamp_rect(extra).center().toPoint())
    assert grid.order == [*recorded, extra]
    assert view.table1.text() != before and "edited, not saved" in view.table1.text()
    assert Session.open(estimated_session).plan == recorded          # nothing written yet
    qtbot.mouseClick(view.save_button, Qt.MouseButton.LeftButton)
    idle(w)
    assert Session.open(estimated_session).plan == [*recorded, extra]
    qtbot.mouseClick(grid, Qt.MouseButton.LeftButton, pos=grid.lamp_rect(extra).center().toPoint())
    qtbot.mouseClick(view.save_button, Qt.MouseButton.LeftButton)
    idle(w)
    assert Session.open(estimated_session).plan == recorded


def frame_bytes(w) -> bytes:
    """The re-light pane's current image."""
    img = w.views.relight.pane.image
    return bytes(img.constBits()) if img is not None else b""


def test_dragging_the_light_re_renders_the_object(qtbot, make_window, idle, estimated_session):
    w = opened(make_window, idle, estimated_session)
    pane = w.views.relight.pane
    qtbot.waitUntil(lambda: pane.image is not None, timeout=10000)
    first, light0 = frame_bytes(w), w.views.relight.light.copy()
    qtbot.mousePress(pane, Qt.MouseButton.LeftButton, pos=pane.to_xy(0.9, 0.8).toPoint())
    qtbot.waitUntil(lambda: frame_bytes(w) != first, timeout=10000)
    light = w.views.relight.light
    assert not np.allclose(light, light0)
    assert light[2] > light0[2]                                        # dragged up: the light rose
    assert pane.marker == pytest.approx((0.9, 0.8), abs=0.01)
    assert "frame" in w.views.relight.info.text() and "ms" in w.views.relight.info.text()


def test_the_unwrapped_view_renders_the_scan_layout(qtbot, make_window, idle, estimated_session):
    w = opened(make_window, idle, estimated_session)
    qtbot.waitUntil(lambda: w.views.relight.pane.image is not None, timeout=10000)
    w.views.relight.view_combo.setCurrentText("unwrapped")
    qtbot.waitUntil(lambda: w.views.relight.pane.image.width() == 32, timeout=10000)
    assert w.views.relight.pane.image.height() == 32


@pytest.mark.parametrize("view", ["plan", "capture", "results", "relight"])
def test_screenshot_command_writes_a_legible_png_of_each_view(estimated_session, tmp_path, view, qapp):
    out = tmp_path / f"{view}.png"
    assert main(["gui", str(estimated_session), "--screenshot", str(out), "--view", view]) == 0
    img = QImage(str(out))
    assert img.width() >= 1200 and img.height() >= 800
    small = img.scaled(200, 120)
    colours = {small.pixel(x, y) for x in range(small.width()) for y in range(small.height())}
    assert len(colours) > 100                                          # plots and text, not a blank window


def test_gui_without_a_display_says_so(monkeypatch, capsys):
    for var in ("DISPLAY", "WAYLAND_DISPLAY", "QT_QPA_PLATFORM"):
        monkeypatch.delenv(var, raising=False)
    assert main(["gui"]) == 2
    assert "no display" in capsys.readouterr().err


def test_range_scan_without_a_lab_is_a_message_not_a_crash(make_window, idle, estimated_session):
    w = opened(make_window, idle, estimated_session)
    w.controller.range_scan()
    assert w.views.messages.kind == "error" and "connect to the lab first" in w.views.messages.text


def test_method_iii_runs_with_a_live_curve_and_renders_a_rig_lamp_with_interreflection(qtbot, make_window, idle,
                                                                                     estimated_session, tmp_path):
    session = shutil.copytree(estimated_session, tmp_path / "copy")
    w = opened(make_window, idle, session)
    ev = w.views.estimate
    ev.checks["local"].setChecked(False)
    ev.checks["photon"].setChecked(True)
    ev.forms["photon"].editor("photons").setValue(20000)
    qtbot.mouseClick(ev.run_button, Qt.MouseButton.LeftButton)
    idle(w, timeout=120)
    assert w.views.messages.kind != "error", w.views.messages.text
    assert ev.live_points and ev.live_points[0]["iteration"] == 0      # drawn while it ran
    report = Session.open(session).read_results("photon").report
    assert report["iterations"]
    rv = w.views.relight
    rv.method_combo.setCurrentText("photon")
    qtbot.waitUntil(lambda: rv.inter_button.isEnabled(), timeout=10000)
    qtbot.mouseClick(rv.inter_button, Qt.MouseButton.LeftButton)
    qtbot.waitUntil(lambda: "interreflected" in rv.info.text(), timeout=60000)
    assert "forward model" in rv.info.text()


@pytest.mark.parametrize("view", ["estimate", "results"])
def test_a_session_with_nothing_estimable_shows_its_views_without_a_crash(tmp_path, view, qapp):
    from app.methods.pipeline import estimate_session, load_estimation_config
    from app.quality.stress import damage_captures, render_session, saturate_all, sphere

    session = render_session(tmp_path / "saturated", sphere(), [5, 29], rows=16, cols=16)
    damage_captures(session, saturate_all)
    estimate_session(session, ["local", "photon"], load_estimation_config())
    out = tmp_path / f"{view}.png"
    assert main(["gui", str(session.path), "--screenshot", str(out), "--view", view]) == 0
    assert QImage(str(out)).width() >= 1200


def test_knobs_read_in_words_with_units_and_their_documentation_as_tooltip(qtbot):
    from PySide6.QtWidgets import QFormLayout

    view = EstimateView(load_estimation_config(), list(METHODS))
    qtbot.addWidget(view)
    form = view.forms["local"]
    layout = form.layout()
    assert isinstance(layout, QFormLayout)
    labels = {layout.itemAt(i, QFormLayout.ItemRole.LabelRole).widget().text(): i for i in range(layout.rowCount())}
    assert {"minimum Δθ_r² (deg²)", "minimum cosine", "window (px)", "detect θ (deg)"} <= set(labels)
    tip = form.editor("min_dtheta2_deg2").toolTip()
    assert "min_dtheta2_deg2" in tip and "ill-conditioned" in tip


def test_colour_bars_end_at_the_robust_percentile_and_say_how_much_is_clipped():
    from app.gui.figures import robust_range

    values = np.concatenate([np.linspace(0.0, 0.5, 995), np.full(5, 6.0), [np.nan]])
    rng = robust_range(values)
    assert 0.5 <= rng.vmax < 0.6 and abs(rng.above - 0.005) < 1e-9      # the five outliers lie above the bar
    assert rng.label("rho_s") == "rho_s\nclipped at the 99.5th pct.: 0.5% above"
    assert robust_range(np.linspace(0, 1, 10)).label("sigma") == "sigma"          # nothing above: no clip said


def test_the_results_view_reads_out_the_pixel_under_the_pointer(qtbot, make_window, idle, estimated_session):
    from matplotlib.backend_bases import MouseEvent

    w = opened(make_window, idle, estimated_session)
    w.show_view("results")
    view = w.views.results
    qtbot.waitUntil(lambda: any(ax.images for ax in view.canvas.figure.axes), timeout=20000)
    res = Session.open(estimated_session).read_results("local")
    row, col = np.argwhere(diffuse_state(res.flags) == ESTIMATED)[0]        # a pixel with its own rho_d
    rig = Session.open(estimated_session).rig
    ax = view.canvas.figure.axes[0]
    x = (col + 0.5) / rig.n_cols * 360.0
    y = rig.z_min + (row + 0.5) / rig.n_rows * (rig.z_max - rig.z_min)
    view.canvas.draw()
    px, py = ax.transData.transform((x, y))
    view.canvas.callbacks.process("motion_notify_event", MouseEvent("motion_notify_event", view.canvas, px, py))
    text = view.readout.text()
    assert text.startswith(f"row {row}, col {col}: rho_d (") and "rho_d estimated" in text
    assert "captured (mean RGB) per lamp" in text
    assert view.toolbar is not None and view.toolbar.actions()                     # zoom, pan, save


def test_the_range_view_reads_out_range_and_normal_under_the_pointer(make_window, idle, estimated_session):
    from matplotlib.backend_bases import MouseEvent

    w = opened(make_window, idle, estimated_session)
    plots = w.views.range.plots
    ax = plots.canvas.figure.axes[0]
    rig = Session.open(estimated_session).rig
    r = Session.open(estimated_session).read_range()
    row, col = np.argwhere(np.isfinite(r))[0]
    plots.canvas.draw()
    px, py = ax.transData.transform(((col + 0.5) / rig.n_cols * 360.0,
                                     rig.z_min + (row + 0.5) / rig.n_rows * (rig.z_max - rig.z_min)))
    plots.canvas.callbacks.process("motion_notify_event", MouseEvent("motion_notify_event", plots.canvas, px, py))
    assert plots.readout.text().startswith(f"row {row}, col {col}: range {abs(float(r[row, col])):.5f} m")
