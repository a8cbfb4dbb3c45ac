"""The operator's actions: each runs the same app function as the CLI on a worker, then updates the views.

Holds the GUI's state (the lab link, the open session, the plan shown) and nothing else: acquisition is
app.acquisition.run (through app/gui/acquire.py), planning app.acquisition.planning, estimation
app.methods.pipeline, re-lighting app.methods.relight; the views only display and emit requests.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PySide6.QtCore import QObject
from PySide6.QtGui import QImage

from app.acquisition.errors import LAMPS_ALL_OFF, LampReadback
from app.acquisition.events import AcquisitionEvent, Stage
from app.acquisition.planning import PlanOutcome, load_planner_config, log_fields, plan_session, replan, with_choices
from app.acquisition.scan import format_summary
from app.configs import rig_for
from app.gui import acquire
from app.gui.devices import DevicesPanel
from app.gui.imaging import auto_exposure, to_qimage, tone_map
from app.gui.lab_link import LabLink
from app.gui.loaders import PlanPair, Snapshot, Thumb, log_text, open_session, plan_view_data, snapshot, thumb
from app.gui.message_bar import MessageBar
from app.gui.recent import LABS, SESSIONS, remember
from app.gui.render_thread import FrameRequest, RenderThread
from app.gui.session_panel import SessionPanel
from app.gui.views.capture_view import CaptureView
from app.gui.views.estimate_view import EstimateView
from app.gui.views.plan_view import PlanView
from app.gui.views.range_view import RangeView
from app.gui.views.relight_view import RelightView
from app.gui.views.results_view import ResultsView
from app.gui.workers import Callbacks, Report, TaskRunner
from app.methods.pipeline import METHODS, estimate_session
from app.methods.relight import RelitSurface, RigLampRender, has_forward_model, render_rig_lamp, session_surface
from app.session.store import Session

log = logging.getLogger(__name__)


@dataclass
class Views:
    """The panels and views the controller drives."""

    messages: MessageBar
    devices: DevicesPanel
    session: SessionPanel
    range: RangeView
    plan: PlanView
    capture: CaptureView
    estimate: EstimateView
    results: ResultsView
    relight: RelightView


class Controller(QObject):
    """Operator actions -> worker tasks -> view updates."""

    def __init__(self, views: Views, parent: QObject | None = None) -> None:
        super().__init__(parent)
        self.v = views
        self.runner = TaskRunner(self)
        self.runner.busy_changed.connect(lambda _busy: self.update_actions())
        self.link: LabLink | None = None
        self.session_path: Path | None = None
        self.snap: Snapshot | None = None
        self.plans: PlanPair | None = None
        self.shown_plan: PlanOutcome | None = None
        self.planner_cfg = load_planner_config()
        self.surface: RelitSurface | None = None
        self.exposure: float | None = None
        self.results_method: str | None = None
        self.closing = False
        self.render = RenderThread()
        self.render.frame.connect(self._frame)
        self.render.failed.connect(self.error)
        self.render.start()
        self._wire()
        self.update_actions()

    def _wire(self) -> None:
        """Connect the views' requests to the actions."""
        v = self.v
        v.devices.connect_requested.connect(self.connect_lab)
        v.devices.disconnect_requested.connect(self.disconnect_lab)
        v.devices.refresh_requested.connect(self.refresh_devices)
        v.session.new_requested.connect(self.new_session)
        v.session.open_requested.connect(self.open_session)
        v.range.scan_requested.connect(self.range_scan)
        v.plan.plan_requested.connect(self.plan)
        v.plan.lamps_edited.connect(self.edit_plan)
        v.plan.save_requested.connect(self.save_plan)
        v.plan.reset_requested.connect(self.reset_plan)
        v.capture.capture_requested.connect(self.capture)
        v.capture.abort_requested.connect(self.all_off_abort)
        v.estimate.run_requested.connect(self.estimate)
        v.estimate.abort_requested.connect(self.runner.abort_all)
        v.estimate.error.connect(self.error)
        v.results.method_chosen.connect(self.show_results)
        v.relight.method_chosen.connect(self.load_relight)
        v.relight.light_changed.connect(self.request_frame)
        v.relight.settings_changed.connect(lambda: self.request_frame(v.relight.light))
        v.relight.interreflection_requested.connect(self.render_interreflection)

    # ------------------------------------------------------------ plumbing

    def _start(self, name: str, fn: Callable[[Report, threading.Event], Any], done: Callable[[Any], None] | None = None,
               progress: Callable[[Any], None] | None = None, failed: Callable[[str], None] | None = None,
               exclusive: bool = False) -> bool:
        """Run a task; refusals and failures become messages."""
        try:
            self.runner.start(name, fn, Callbacks(done=done, progress=progress, failed=failed or self.error),
                              exclusive=exclusive)
        except RuntimeError as exc:
            self.error(str(exc))
            return False
        self.update_actions()
        return True

    def error(self, message: str) -> None:
        """Show an error in the message bar and the event log."""
        log.warning("%s", message)
        self.v.messages.show_message(message, "error")
        self.v.capture.log_line(message, fault=True)

    def notice(self, message: str) -> None:
        """Show a notice in the message bar and the event log."""
        self.v.messages.show_message(message, "info")
        self.v.capture.log_line(message)

    def update_actions(self) -> None:
        """Enable what makes sense now."""
        names = self.runner.running()
        busy = self.runner.exclusive_running()
        info = self.snap.info if self.snap else None
        connected = self.link is not None
        self.v.devices.set_connected(connected, busy="connect" in names)
        self.v.range.scan_button.setEnabled(connected and info is not None and not busy)
        self.v.plan.set_enabled(bool(info and info["range"]) and not busy, self.plans is not None and not busy)
        self.v.capture.set_state("capture" in names, connected and info is not None and not busy)
        self.v.estimate.set_state("estimate" in names, bool(info and info["captured"]) and not busy)

    def _need(self, what: str, link: bool = True) -> bool:
        """True when a session (and, if asked, a lab) is there; else an error naming what is missing."""
        if self.session_path is None:
            self.error(f"{what}: open or create a session first")
            return False
        if link and self.link is None:
            self.error(f"{what}: connect to the lab first")
            return False
        return True

    # ------------------------------------------------------------ devices

    def connect_lab(self, lab_path: str, scene: str) -> None:
        """Read the lab config, start its simulated lab if it is one, connect both devices."""
        if self.link is not None:
            return
        path = self.session_path

        def work(report: Report, abort: threading.Event) -> tuple[LabLink, list]:
            link = LabLink.connect(lab_path, scene)
            try:
                if path is not None:
                    link.use_session(open_session(path))
                return link, link.rows()
            except BaseException:
                link.close()
                raise

        self.v.devices.set_connected(False, busy=True)
        self._start("connect", work, done=self._connected, exclusive=True)

    def _connected(self, result: tuple[LabLink, list]) -> None:
        """A link is up (closed again at once if the window is closing)."""
        link, rows = result
        if self.closing:
            link.close()
            return
        self.link = link
        self.v.devices.show_recent(remember(LABS, str(link.spec.path)))
        self._show_rows(rows)
        self.notice(f"connected: {link.devices.digitizer.device}, {link.devices.lamp_bank.device}; "
                    f"{LAMPS_ALL_OFF}")

    def _show_rows(self, rows: list) -> None:
        """The device table with a one-line summary."""
        if self.link is None:
            return
        what = "simulated lab (started by this program)" if self.link.simulated else "lab"
        self.v.devices.show_rows(rows, f"connected to the {what}: {self.link.spec.path.name}")

    def refresh_devices(self) -> None:
        """Ask both devices for their state (not while a device task runs)."""
        link = self.link
        if link is None or self.runner.exclusive_running():
            return
        self._start("devices", lambda r, a: link.rows(), done=self._show_rows)

    def disconnect_lab(self) -> None:
        """All lamps off, close the links, stop a simulated lab."""
        link, self.link = self.link, None
        if link is None:
            return
        self._start("disconnect", lambda r, a: link.close(), exclusive=True,
                    done=lambda lamps: (self.v.devices.clear_rows(), self._lamps_notice("disconnected", lamps)))

    def all_off_abort(self) -> None:
        """The big button: abort every task, switch every lamp off and read the coils back."""
        self.runner.abort_all()
        link = self.link
        if link is None:
            self.notice("abort: every task asked to stop (no lab connected)")
            return

        self._start("all lamps off", lambda r, a: link.all_off(), done=lambda lamps: self._lamps_notice("abort", lamps))

    def _lamps_notice(self, what: str, lamps: LampReadback | None) -> None:
        """What the final read-back of the lamps found: a notice when all read back off, else an error."""
        text = f"{what}; {(lamps or LampReadback.unknown('the lamp bank', 'no read-back was made')).summary()}"
        if lamps is not None and lamps.all_off:
            self.notice(text)
        else:
            self.error(text)

    # ------------------------------------------------------------ session

    def new_session(self, name: str, rig_path: str, rows: int, cols: int, out: str, operator: str = "",
                    notes: str = "") -> None:
        """Create a session folder (recording the lab it is scanned in, the operator and notes), then open it."""
        if not out:
            self.error("new session: choose an output folder")
            return
        link = self.link

        def work(report: Report, abort: threading.Event) -> Path:
            rig = rig_for(rig_path or None, rows or None, cols or None)
            table = link.turntable if link is not None else None
            extra: dict = {}
            if link is not None:
                extra["acquisition"] = {"lab": str(link.spec.path), "simulated": link.simulated}
                if link.simulated:
                    extra["render"] = link.render_table()
            s = Session.create(out, rig, name or "object", scene=table.scene if table else None,
                               seed=table.options.seed if table else None, extra=extra,
                               operator=operator or None, notes=notes or None)
            if link is not None:
                link.use_session(s)
            return s.path

        self._start("new session", work, done=self.open_session, exclusive=True)

    def open_session(self, path: str | Path) -> None:
        """Show a recorded (or new) session: checklist, range, plan, captures, results."""
        if not str(path):
            self.error("open: give a session folder")
            return
        if self.runner.exclusive_running():
            self.error(f"open: wait until {', '.join(self.runner.running())} has finished (or abort it)")
            return
        self.session_path = Path(path)
        self.snap, self.plans, self.shown_plan, self.surface, self.results_method = None, None, None, None, None
        for view in (self.v.range, self.v.plan, self.v.capture, self.v.results):
            view.clear()
        self.v.relight.clear()
        self.reload(first=True, plan=True, results=True)

    def reload(self, first: bool = False, plan: bool = False, results: bool = False) -> None:
        """Read the session again and refresh the views (the plan and the maps when asked)."""
        path = self.session_path
        if path is None:
            return
        link = self.link if first and not self.runner.exclusive_running() else None

        def work(report: Report, abort: threading.Event) -> Snapshot:
            snap = snapshot(path)
            if link is not None:
                link.use_session(open_session(path))
            return snap

        self._start("load session", work, done=lambda s: self._show_snapshot(s, first, plan, results),
                    failed=self._load_failed)

    def _load_failed(self, message: str) -> None:
        """A session that cannot be read is closed in the GUI."""
        self.session_path, self.snap = None, None
        self.error(message)
        self.update_actions()

    def _show_snapshot(self, snap: Snapshot, first: bool, plan: bool, results: bool) -> None:
        """Fill the views from a snapshot, then load the plan and the maps if asked."""
        if snap.path != self.session_path:
            return
        self.snap = snap
        if first:
            self.v.session.show_recent(remember(SESSIONS, str(Path(snap.path).resolve())))
        self.v.session.show_steps(str(snap.path), snap.summary, snap.steps)
        if snap.range_image is not None:
            self.v.range.show_range(snap.range_image, snap.normals, snap.rig)
        self._show_captures(snap, first)
        methods = [m for m in METHODS if m in snap.reports] + [m for m in snap.reports if m not in METHODS]
        self.v.estimate.show_reports({m: snap.reports[m] for m in methods})
        current = self.results_method if self.results_method in methods else (methods[-1] if methods else None)
        self.v.results.set_methods(methods, current)
        self.v.relight.set_methods(methods, current)
        if plan and snap.info["range"]:
            self.load_plan()
        elif self.plans is not None:
            self._show_recorded_plan()
        if results and current is not None:
            self.show_results(current)
            self.load_relight(current)
        self.update_actions()

    def _show_captures(self, snap: Snapshot, first: bool) -> None:
        """Thumbnails and counts of a session's captures (and, when first opened, its log)."""
        info = snap.info
        wanted = info["planned"] + [p for p in info["held_out"] if p not in info["planned"]]
        self.v.capture.show_counts(len([p for p in wanted if p in info["captured"]]), len(wanted))
        self.v.capture.thumbs.clear()
        for t in snap.thumbs:
            self.v.capture.add_thumbnail(t.lamp, t.rgb)
        if first:
            self.v.capture.log_line(f"opened session {snap.path} ({snap.summary})")
            for record in snap.log:
                text, fault = log_text(record)
                self.v.capture.log_line(text, fault, stamp=False)

    # ------------------------------------------------------------ range scan and plan

    def range_scan(self) -> None:
        """One range scan with the lamps off, stored in the session."""
        if not self._need("range scan"):
            return
        path, link = self.session_path, self.link
        self.plans = None
        self.v.capture.begin()
        self._start("range scan", lambda r, a: acquire.scan_range(open_session(path), link, r, a), exclusive=True,
                    progress=self._on_event, failed=self._device_failed,
                    done=lambda res: self._after_device_task(
                        "range scan already recorded" if res.range_reused else "range scan stored", plan=True))

    def load_plan(self) -> None:
        """Plan the session's range scan (for the curves and edits) and show what the session records."""
        path, cfg = self.session_path, self.planner_cfg
        self._start("plan view", lambda r, a: plan_view_data(path, cfg), done=self._plan_loaded)

    def _plan_loaded(self, pair: PlanPair | None) -> None:
        """The planner's outcome is in: show the recorded plan (or the planner's suggestion)."""
        if pair is None:
            return
        self.plans = pair
        self._show_recorded_plan()
        self.update_actions()

    def _show_recorded_plan(self) -> None:
        """The session's recorded plan, or the planner's unsaved suggestion when none is recorded."""
        if self.plans is None or self.snap is None:
            return
        recorded = self.snap.info["planned"]
        outcome = self.plans.recorded if self.plans.recorded is not None else self.plans.planner
        if recorded and recorded != outcome.report["selected"]:
            outcome = replan(self.plans.planner, recorded, self.planner_cfg)
        self._show_plan(outcome, edited=not recorded)

    def _show_plan(self, outcome: PlanOutcome, edited: bool) -> None:
        """Show a plan outcome, lamps coloured by the planner's own criteria."""
        self.shown_plan = outcome
        planner = self.plans.planner.report if self.plans else outcome.report
        kinds = dict(zip(planner["selected"], planner["curve"]["kinds"], strict=False))
        captured = set(self.snap.info["captured"]) if self.snap else set()
        self.v.plan.show_plan(outcome, captured, edited, kinds)

    def plan(self, planner: str, classify: str) -> None:
        """Run the planner on the range scan and record its lamps (refscan plan DIR)."""
        if not self._need("plan", link=False):
            return
        cfg = with_choices(load_planner_config(), planner, classify)
        self.planner_cfg = cfg
        path = self.session_path
        self._start("plan", lambda r, a: plan_session(path, cfg), done=self._planned, exclusive=True)

    def _planned(self, outcome: PlanOutcome) -> None:
        """The plan is recorded."""
        self.plans = PlanPair(outcome, outcome)
        self._show_plan(outcome, edited=False)
        self.notice(f"planned {outcome.report['n_selected']} lamps: {outcome.report['table1']}")
        self.reload()

    def edit_plan(self, order: list[int]) -> None:
        """The operator added or dropped a lamp: coverage from the planner's classes, not saved yet."""
        if self.plans is None:
            return
        try:
            outcome = replan(self.plans.planner, order, self.planner_cfg)
        except ValueError as exc:
            self.error(str(exc))
            return
        recorded = self.snap.info["planned"] if self.snap else []
        self._show_plan(outcome, edited=order != recorded)

    def save_plan(self) -> None:
        """Record the lamps shown (the operator's edits) in session.toml."""
        if self.shown_plan is None or not self._need("save plan", link=False):
            return
        lamps = list(self.shown_plan.report["selected"])
        if not lamps:
            self.error("save plan: a plan needs at least one lamp")
            return
        path, fields = self.session_path, log_fields(self.shown_plan.report)

        def work(report: Report, abort: threading.Event) -> None:
            s = open_session(path)
            s.set_plan(lamps)
            s.log("plan_edited", **fields)

        self._start("save plan", work, exclusive=True,
                    done=lambda _r: (self.notice(f"plan saved: {len(lamps)} lamps"), self.reload()))

    def reset_plan(self) -> None:
        """Back to the recorded plan."""
        self._show_recorded_plan()

    # ------------------------------------------------------------ capture

    def capture(self) -> None:
        """The lamps still missing, through app.acquisition.run's steps (range scan and plan too if missing)."""
        if not self._need("capture"):
            return
        path, link = self.session_path, self.link

        def work(report: Report, abort: threading.Event) -> str:
            session = open_session(path)
            stored = {"k": -1}

            def sink(ev: AcquisitionEvent) -> None:
                report(ev)
                if ev.stage == Stage.CAPTURE and ev.lamp is not None and ev.k > stored["k"] >= 0:
                    report(thumb(session, ev.lamp))
                if ev.stage == Stage.CAPTURE:
                    stored["k"] = ev.k

            result = acquire.capture(session, link, sink, abort)
            return format_summary(session, result)

        self.v.capture.begin()
        self._start("capture", work, exclusive=True, progress=self._on_event, failed=self._device_failed,
                    done=lambda text: self._after_device_task(text, plan=self.plans is None))

    def _on_event(self, item: object) -> None:
        """An acquisition event or a new thumbnail."""
        if isinstance(item, Thumb):
            self.v.capture.add_thumbnail(item.lamp, item.rgb)
        elif isinstance(item, AcquisitionEvent):
            self.v.capture.on_event(item)
            if item.stage == Stage.RANGE and item.percent is not None:
                self.v.range.status.setText(f"range scan: {item.percent}%")
            self._live_states(item)

    def _live_states(self, ev: AcquisitionEvent) -> None:
        """What the devices are doing, from the acquisition's own events (no extra bus traffic)."""
        if ev.percent is None:
            return
        what = "range" if ev.stage == Stage.RANGE else f"texture (lamp {ev.lamp})"
        self.v.devices.set_state("digitizer", f"scanning {what}: {ev.percent}%")
        if ev.stage == Stage.CAPTURE and ev.lamp is not None:
            self.v.devices.set_state("lamp bank", f"lamp {ev.lamp} on (only)")

    def _after_device_task(self, message: str, plan: bool = False) -> None:
        """A device task finished: the notice, the session and the device states again."""
        self.notice(message)
        self.reload(plan=plan)
        self.refresh_devices()

    def _device_failed(self, message: str) -> None:
        """A device task failed or was aborted: show why, what the lamps read back (workers.readable ends the
        message with it), and where the session stands; only an abort with every lamp read back off is a notice."""
        if "aborted" in message and message.endswith(LAMPS_ALL_OFF):
            self.notice(f"{message}; Capture resumes where it stopped")
        else:
            self.error(message)
        self.reload()
        self.refresh_devices()

    # ------------------------------------------------------------ estimation and results

    def estimate(self, methods: list[str], cfg: object) -> None:
        """Run the methods on the session (refscan estimate DIR --methods ...)."""
        if not self._need("estimate", link=False):
            return
        path = self.session_path

        def work(report: Report, abort: threading.Event) -> dict:
            return estimate_session(Session.open(path), methods, cfg, events=report, cancel=abort)

        self.v.estimate.begin()
        self.results_method = methods[-1] if methods else None
        self._start("estimate", work, exclusive=True, progress=self.v.estimate.on_progress,
                    done=lambda reports: (self.notice(f"estimated: {', '.join(reports)}"),
                                          self.reload(results=True)))

    def show_results(self, method: str) -> None:
        """Load and draw one method's parameter maps."""
        path = self.session_path
        if path is None or not method:
            return
        self.results_method = method
        def work(report: Report, abort: threading.Event) -> tuple:
            s = open_session(path)
            captures = {p: s.read_capture(p) for p in s.intact_lamps()}           # what the read-out shows
            return s.read_results(method), s.rig, captures

        self._start("results", work, done=lambda res: self.v.results.show_results(method, *res))

    # ------------------------------------------------------------ re-lighting

    def load_relight(self, method: str) -> None:
        """Gather the surface and one method's parameters for re-lighting."""
        path = self.session_path
        if path is None or not method:
            return
        self._start("re-light surface", lambda r, a: session_surface(open_session(path), method),
                    done=self._relight_ready)

    def _relight_ready(self, surface: RelitSurface) -> None:
        """A surface to re-light: place the light and render (the exposure is set by the first frame)."""
        self.surface, self.exposure = surface, None
        self.v.relight.set_rig(surface.rig)
        method = self.v.relight.method_combo.currentText()
        lamps = self.snap.info["captured"] if self.snap else []
        self.v.relight.set_forward(method, has_forward_model(method), lamps)

    def render_interreflection(self, method: str, lamp: int) -> None:
        """A captured rig lamp re-rendered with the method's own forward model (all interreflections)."""
        path = self.session_path
        if path is None:
            return
        self._start("interreflection", lambda r, a: render_rig_lamp(open_session(path), method, lamp),
                    done=self._show_rig_lamp)

    def _show_rig_lamp(self, r: RigLampRender) -> None:
        """Show a forward-model render beside its numbers."""
        rgb = tone_map(r.full, auto_exposure(r.captured) * 2.0 ** self.v.relight.stops)
        self.v.relight.show_still(to_qimage(rgb), (
            f"lamp {r.lamp} re-rendered with {self.v.relight.method_combo.currentText()}'s forward model: "
            f"{100 * r.indirect_share:.1f}% of the light interreflected, mean |capture - render| = "
            f"{100 * r.relative_error:.1f}% of the mean capture (unwrapped scan layout; drag to go back)"))

    def request_frame(self, light: np.ndarray | None) -> None:
        """Render the scene under this light (the render thread drops frames it cannot keep up with)."""
        if self.surface is None or light is None:
            return
        rv = self.v.relight
        self.render.request(FrameRequest(self.surface, rv.spec, np.asarray(light, float), rv.shadows_check.isChecked(),
                                         self.exposure, rv.stops))

    def _frame(self, image: QImage, ms: float, light: np.ndarray, points: int) -> None:
        """A rendered frame (the first one of a surface fixes the exposure)."""
        if self.surface is None:
            return
        if self.exposure is None:
            self.exposure = self.render.exposure
        self.v.relight.show_frame(image, ms, light, self.render.median_ms(), points)

    # ------------------------------------------------------------ shutdown

    def close(self, timeout_s: float = 20.0) -> None:
        """Abort every task, wait for them, all lamps off and the lab closed, the render thread stopped."""
        self.closing = True
        if self.runner.running():
            self.runner.abort_all()
            if not self.runner.wait(timeout_s):
                log.error("closing with tasks still running: %s", ", ".join(self.runner.running()))
        link, self.link = self.link, None
        if link is not None:
            try:
                link.close()
            except Exception as exc:  # report, but let the window close
                log.error("closing the lab failed: %s", exc)
        self.render.stop()
