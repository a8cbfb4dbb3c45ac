"""One acquisition over connected lab devices: range scan -> plan -> per lamp: on, scan, check, store, off.

Three public steps, each resumable and each a run of its own (log lines, events, cancel token, lamps off on every
exit, driver errors raised as AcquisitionError): `scan_range` (range.exr), `plan` ([plan]) and `capture` (one lamp,
a list, or every pending lamp). `acquire` is their composition in one run. Every completed step is recorded before
the next begins (range.exr, [plan], each [captures.lamp_XXX] with its sha256 in session.toml; one log.jsonl line
per step), so a session that was interrupted at any point -- exception, cancel token, Ctrl-C, kill -9 -- continues
where it stopped and captures only the lamps that are not stored and verified. See docs/acquisition.md.
"""

from __future__ import annotations

import logging
import signal
import statistics
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from numbers import Integral
from pathlib import Path

import numpy as np

from app.acquisition.config import AcquisitionConfig
from app.acquisition.devices import LabDevices
from app.acquisition.errors import AcquisitionAborted, AcquisitionError, Interrupted, device_failure
from app.acquisition.events import AcquisitionEvent, EventSink, Stage, ignore
from app.acquisition.image_check import ImageRejected, check_lit_lamps, check_range, check_texture
from app.acquisition.planning import load_planner_config, log_fields, plan_range
from app.session.exr import ExrError, read_exr
from app.session.store import RANGE, Session
from drivers.digitizer import ScanKind
from drivers.errors import DeviceBusy, DeviceError, DeviceFault, ImageError, LampsNotOff, ReadbackMismatch
from drivers.lamp_readback import LampReadback
from estimation.planning.planner import PlannerConfig

log = logging.getLogger(__name__)
DRIVER_LOGGER = "drivers"
# What a new try of a capture may clear: a digitizer or relay-board fault reply, a bad drop-folder file, coils
# that read back wrong (a stuck relay fails again on the next try's read-back and ends the session).
RETRYABLE = (DeviceFault, ImageError, ReadbackMismatch)


@dataclass(frozen=True)
class LampTiming:
    """Wall time of one capture step and the part spent inside Digitizer.scan (turn, render, image wait)."""

    lamp: int
    total_s: float
    scan_s: float

    @property
    def overhead_s(self) -> float:
        """Everything but the scan: switching and read-back, image checks, storing, logging."""
        return self.total_s - self.scan_s


@dataclass
class AcquisitionResult:
    """What one run (acquire() or a single step) did."""

    captured: list[int] = field(default_factory=list)
    reused: list[int] = field(default_factory=list)
    range_reused: bool = False
    plan_report: dict | None = None
    timings: list[LampTiming] = field(default_factory=list)
    seconds: float = 0.0
    lamps: LampReadback | None = None   # the final read-back after the last switch-off (None: a run without devices)

    def overhead_median(self) -> float | None:
        """Median acquisition overhead per captured lamp, s (None if nothing was captured)."""
        return statistics.median(t.overhead_s for t in self.timings) if self.timings else None


Lamps = int | Sequence[int] | None


def scan_range(session: Session, devices: LabDevices, *, events: EventSink | None = None,
               cancel: threading.Event | None = None) -> AcquisitionResult:
    """The range scan with every lamp off, checked and stored (reused if recorded); lamps off on every exit."""
    run = _Run(session, devices, events, cancel)
    return run.execute(run.range, done=run.range_done)


def plan(session: Session, *, planner: PlannerConfig | None = None, events: EventSink | None = None,
         cancel: threading.Event | None = None) -> AcquisitionResult:
    """Plan the lamps from the stored range image and record them (reused if the session has a plan)."""
    config = planner or load_planner_config()
    run = _Run(session, None, events, cancel)
    return run.execute(lambda: run.plan(config), done=run.plan_done)


def capture(
    session: Session,
    devices: LabDevices,
    config: AcquisitionConfig | None = None,
    *,
    lamps: Lamps = None,
    events: EventSink | None = None,
    cancel: threading.Event | None = None,
    capture_meta: Mapping[str, str | int | float | bool] | None = None,
) -> AcquisitionResult:
    """Capture `lamps` (one, a list, or None = every pending lamp) that are not stored and verified; lamps off."""
    asked = _requested(session, lamps)
    run = _Run(session, devices, events, cancel, config, capture_meta)
    return run.execute(lambda: run.captures(asked), done=run.captures_done)


def acquire(
    session: Session,
    devices: LabDevices,
    config: AcquisitionConfig | None = None,
    *,
    planner: PlannerConfig | None = None,
    events: EventSink | None = None,
    abort: threading.Event | None = None,
    capture_meta: Mapping[str, str | int | float | bool] | None = None,
) -> AcquisitionResult:
    """Finish the session's acquisition (all of it, or what an interrupted run left); lamps off on every exit.

    The composition of scan_range, plan and capture in one run: one acquisition_started ... acquisition_finished
    in the log, one event stream CONNECT .. DONE, one cancel token (`abort`).
    """
    planner_config = planner or load_planner_config()
    run = _Run(session, devices, events, abort, config, capture_meta)

    def steps() -> None:
        run.range()
        run.plan(planner_config)
        run.captures(None)

    return run.execute(steps, done=run.captures_done)


def _requested(session: Session, lamps: Lamps) -> list[int] | None:
    """The lamps a capture asks for, in the order given (None = every pending lamp); each planned or held out."""
    if lamps is None:
        return None
    asked = list(dict.fromkeys(int(p) for p in ([lamps] if isinstance(lamps, Integral) else lamps)))
    wanted = set(session.plan) | set(session.held_out)
    stray = [p for p in asked if p not in wanted]
    if stray:
        raise ValueError(f"session {session.path}: lamp(s) {stray} are neither planned nor held out")
    return asked


class _Run:
    """The state of one run: a single step, or acquire()'s composition of all three."""

    def __init__(self, session: Session, devices: LabDevices | None, sink: EventSink | None,
                 cancel: threading.Event | None, config: AcquisitionConfig | None = None,
                 meta: Mapping[str, str | int | float | bool] | None = None) -> None:
        self.session, self.devices = session, devices
        self.config, self.meta = config or AcquisitionConfig(), dict(meta or {})
        self.sink, self.abort = sink or ignore, cancel or threading.Event()
        self.dig = devices.digitizer if devices is not None else None
        self.bank = devices.lamp_bank if devices is not None else None
        self.shape = (session.rig.n_rows, session.rig.n_cols)
        self.result = AcquisitionResult()
        self.step = "start"
        self.k = self.n = 0
        self.scan_s = 0.0
        self.t0 = time.perf_counter()

    # ------------------------------------------------------------------ flow
    def execute(self, steps: Callable[[], None], done: Callable[[], str]) -> AcquisitionResult:
        """Run the steps between the opening and closing log lines; on any failure lamps off, log it, and raise."""
        handler = _SessionLogHandler(self.session)
        logging.getLogger(DRIVER_LOGGER).addHandler(handler)
        try:
            if self.devices is not None:
                self.session.log("acquisition_started", **self.devices.describe())
                self._emit(Stage.CONNECT, f"connected to {self.dig.device} and {self.bank.device}")
            steps()
            self._finish(done())
            return self.result
        except AcquisitionAborted as exc:
            exc.lamps = self._stopped(exc, "acquisition_aborted", Stage.ABORTED)
            raise
        except KeyboardInterrupt as exc:   # Ctrl-C, and SIGTERM / SIGHUP where the caller raises them as Interrupted
            stop = exc if isinstance(exc, Interrupted) else Interrupted(signal.SIGINT)
            stop.lamps = self._stopped(stop, "acquisition_aborted", Stage.ABORTED)
            if stop is exc:
                raise
            raise stop from exc
        except DeviceError as exc:
            err = device_failure(exc, self.step)
            err.lamps = self._stopped(err, "acquisition_failed", Stage.FAILED)
            raise err from exc
        except ImageRejected as exc:
            err = AcquisitionError(self.dig.device, f"{self.step}: check image", str(exc))
            err.lamps = self._stopped(err, "acquisition_failed", Stage.FAILED)
            raise err from exc
        except BaseException as exc:
            self._stopped(exc, "acquisition_failed", Stage.FAILED)
            raise
        finally:
            logging.getLogger(DRIVER_LOGGER).removeHandler(handler)

    def range(self) -> None:
        """Range scan with every lamp off, checked and stored (skipped if range.exr is already recorded)."""
        if (self.session.path / RANGE).is_file():
            self.result.range_reused = True
            self.session.log("range_reused")
            self._emit(Stage.RANGE, "range scan already recorded")
            return
        self.step = "range scan"
        self._check_abort()
        self._emit(Stage.RANGE, "range scan")
        t0 = time.perf_counter()
        path = self.dig.scan(ScanKind.RANGE, progress=self._on_progress(Stage.RANGE, None))
        channels, header = self._read(path, ("r",))
        check_range(channels["r"], self.shape)
        self.session.write_range(channels["r"])
        self.session.log("range_scanned", scan_file=path.name, scan_id=header.get("scan_id"),
                         seconds=round(time.perf_counter() - t0, 4))

    def plan(self, planner: PlannerConfig) -> None:
        """Plan the lamps from the stored range image (skipped if the session already has a plan)."""
        if self.session.plan:
            self.session.log("plan_reused", selected=self.session.plan)
            self._emit(Stage.PLAN, f"plan already recorded: {len(self.session.plan)} lamps")
            return
        self.step = "plan"
        self._check_abort()
        self._emit(Stage.PLAN, "planning the lamps")
        outcome = plan_range(self.session.read_range(), self.session.rig, planner)
        self.session.set_plan(list(outcome.report["selected"]))
        self.session.log("plan", **log_fields(outcome.report))
        self.result.plan_report = outcome.report
        self._emit(Stage.PLAN, f"planned {len(self.session.plan)} lamps")

    def captures(self, lamps: list[int] | None) -> None:
        """Capture the asked lamps (None = every planned, then held-out, lamp) that are not stored and verified.

        k of n counts over the whole session: n planned and held-out lamps, k of them stored.
        """
        wanted = self.session.plan + [p for p in self.session.held_out if p not in self.session.plan]
        pending = self.session.pending_lamps()
        asked = wanted if lamps is None else lamps
        todo = [p for p in asked if p in pending]
        self.session.set_aside_damaged(todo)
        self.result.reused = [p for p in asked if p not in todo]
        self.n, self.k = len(wanted), len(wanted) - len(pending)
        if self.result.reused:
            self.session.log("captures_reused", lamps=self.result.reused)
        for lamp in todo:
            self._capture(lamp)
            self.k += 1

    def range_done(self) -> str:
        """The closing event's message of a range-scan run."""
        return "range scan already recorded" if self.result.range_reused else "range scan stored"

    def plan_done(self) -> str:
        """The closing event's message of a planning run."""
        verb = "planned" if self.result.plan_report is not None else "plan already recorded:"
        return f"{verb} {len(self.session.plan)} lamps"

    def captures_done(self) -> str:
        """The closing event's message of a capture run (and of acquire)."""
        return f"{len(self.result.captured)} captured, {len(self.result.reused)} already stored"

    def _capture(self, lamp: int) -> None:
        """Exactly this lamp on (read back), texture scan, check, store atomically, lamp off."""
        self.step = f"capture lamp {lamp} ({self.k + 1} of {self.n})"
        self._check_abort()
        t0 = time.perf_counter()
        rgb, header, scan_s = self._lit_scan(lamp)
        self.session.write_capture(lamp, rgb, **self._meta(header))
        entry = self.session.capture_entry(lamp) or {}
        self.session.log("capture_stored", lamp=lamp, k=self.k + 1, n=self.n, sha256=entry.get("sha256"))
        self.bank.all_off()
        total = time.perf_counter() - t0
        timing = LampTiming(lamp, total, scan_s)
        self.session.log("lamp_off", lamp=lamp, seconds=round(total, 4), scan_s=round(scan_s, 4),
                         overhead_s=round(timing.overhead_s, 4))
        self.result.captured.append(lamp)
        self.result.timings.append(timing)
        self._emit(Stage.CAPTURE, f"lamp {lamp} stored", k=self.k + 1, lamp=lamp)

    def _lit_scan(self, lamp: int) -> tuple[np.ndarray, dict, float]:
        """A checked texture image under exactly `lamp`; a fault that a new try can clear is tried again."""
        self.scan_s = 0.0
        for attempt in range(self.config.capture_retries + 1):
            try:
                rgb, header = self._scan_once(lamp, attempt)
                return rgb, header, self.scan_s
            except RETRYABLE as exc:
                if isinstance(exc, DeviceBusy) or attempt == self.config.capture_retries:
                    raise
                self._retry(lamp, attempt, exc)
        raise AssertionError("unreachable")  # pragma: no cover

    def _scan_once(self, lamp: int, attempt: int) -> tuple[np.ndarray, dict]:
        """Lamp on (read back), texture scan, coils read back again, image read and checked."""
        self.bank.set_only([lamp])
        self.session.log("lamp_on", lamp=lamp, k=self.k + 1, n=self.n, attempt=attempt)
        self._emit(Stage.CAPTURE, f"lamp {lamp} on", lamp=lamp, percent=0)
        t0 = time.perf_counter()
        try:
            path = self.dig.scan(ScanKind.TEXTURE, progress=self._on_progress(Stage.CAPTURE, lamp))
        finally:
            self.scan_s += time.perf_counter() - t0
        self._check_only_lit(lamp)
        channels, header = self._read(path, ("R", "G", "B"))
        rgb = np.stack([channels[c] for c in ("R", "G", "B")], axis=-1)
        check_lit_lamps(header, lamp)
        check_texture(rgb, self.shape, self.config.black_level, self.config.min_lit_fraction)
        self.session.log("texture_scanned", lamp=lamp, scan_file=path.name, scan_id=header.get("scan_id"),
                         seconds=round(time.perf_counter() - t0, 4))
        return rgb, header

    def _retry(self, lamp: int, attempt: int, exc: DeviceError) -> None:
        """Log a failed try and leave the digitizer ready for the next one (the next try switches the lamp again)."""
        log.warning("%s: %s; trying again", self.step, exc)
        self.session.log("capture_retry", lamp=lamp, attempt=attempt + 1, device=exc.device, error=str(exc))
        if isinstance(exc, DeviceFault) and exc.device == self.dig.device:
            self.dig.clear()

    def _check_only_lit(self, lamp: int) -> None:
        """Read the coils back after the scan: exactly `lamp` must still be on (stuck relay, watchdog, intruder)."""
        states = self.bank.read_states()
        wrong = [p for p, on in enumerate(states) if on != (p == lamp)]
        if wrong:
            mapping = self.bank.profile.mapping
            raise ReadbackMismatch(self.bank.device, "read back after the texture scan",
                                   [(p, *mapping[p], p == lamp, states[p]) for p in wrong])

    def _finish(self, message: str) -> None:
        """Every lamp off and read back (LampsNotOff if one still reads on), the closing log line and event."""
        self.step = "finish"
        if self.bank is not None:
            lamps = self.bank.shut_off()
            if not lamps.all_off:
                raise LampsNotOff(self.bank.device, "all off", lamps)
            self.result.lamps = lamps
        self.result.seconds = time.perf_counter() - self.t0
        median = self.result.overhead_median()
        self.session.log("acquisition_finished", captured=self.result.captured, reused=self.result.reused,
                         seconds=round(self.result.seconds, 3),
                         overhead_s_median=None if median is None else round(median, 4),
                         **_lamps_field(self.result.lamps))
        self._emit(Stage.DONE, message)

    # --------------------------------------------------------------- helpers
    def _read(self, path: Path, names: tuple[str, ...]) -> tuple[dict[str, np.ndarray], dict]:
        """Channels and header of a drop-folder image (ImageError if unreadable or a channel is missing)."""
        step = f"{self.step}: read image"
        try:
            channels, header = read_exr(path)
        except ExrError as exc:
            raise ImageError(self.dig.device, step, str(exc)) from exc
        missing = [c for c in names if c not in channels]
        if missing:
            raise ImageError(self.dig.device, step, f"{path.name} lacks channel(s) {', '.join(missing)}")
        return channels, header

    def _meta(self, header: dict) -> dict:
        """Capture metadata for the manifest: the digitizer's scan id plus the caller's fields."""
        scan_id = header.get("scan_id")
        return {**({"scan_id": int(scan_id)} if isinstance(scan_id, int) else {}), **self.meta}

    def _on_progress(self, stage: Stage, lamp: int | None) -> Callable[[int], None]:
        """The digitizer's progress callback: an event per PROG line, and the abort check."""
        def report(percent: int) -> None:
            self._check_abort()
            self._emit(stage, f"{'range' if lamp is None else f'lamp {lamp}'} {percent}%", lamp=lamp,
                       percent=percent)
        return report

    def _check_abort(self) -> None:
        """Raise AcquisitionAborted once the abort flag is set."""
        if self.abort.is_set():
            raise AcquisitionAborted("acquisition", self.step, "aborted")

    def _emit(self, stage: Stage, message: str, k: int | None = None, lamp: int | None = None,
              percent: int | None = None) -> None:
        """Send one event to the sink."""
        self.sink(AcquisitionEvent(stage, message, self.k if k is None else k, self.n, lamp, percent,
                                   time.perf_counter() - self.t0))

    def _stopped(self, exc: BaseException, event: str, stage: Stage) -> LampReadback | None:
        """Failure path: every lamp off and read back (the bank's shut_off never raises), the log line with the
        read-back, the final event; returns the read-back (None for a run without devices)."""
        lamps = self.bank.shut_off() if self.bank is not None else None
        detail = _stop_detail(exc)
        if lamps is not None and not lamps.all_off:
            detail = f"{detail}; {lamps.summary()}"
        try:
            self.session.log(event, step=self.step, error=detail, kind=type(exc).__name__,
                             device=getattr(exc, "device", None), **_lamps_field(lamps))
        except Exception as log_exc:
            log.error("could not log %s: %s", event, log_exc)
        try:
            self._emit(stage, detail)
        except Exception as sink_exc:
            log.error("event sink failed on %s: %s", stage, sink_exc)
        return lamps


def _stop_detail(exc: BaseException) -> str:
    """What stopped a run, for the log and the final event."""
    if isinstance(exc, Interrupted) and exc.signum != signal.SIGINT:
        return f"interrupted ({exc.signal_name})"
    if isinstance(exc, KeyboardInterrupt):
        return "interrupted (Ctrl-C)"
    return str(exc) or type(exc).__name__


def _lamps_field(lamps: LampReadback | None) -> dict[str, dict]:
    """The closing log line's `lamps_read_back` (known, on, error); nothing for a run without devices."""
    return {} if lamps is None else {"lamps_read_back": lamps.to_log()}


class _SessionLogHandler(logging.Handler):
    """Copies the drivers' warnings (retries, recoveries) into the session's log.jsonl."""

    def __init__(self, session: Session) -> None:
        super().__init__(logging.WARNING)
        self.session = session

    def emit(self, record: logging.LogRecord) -> None:
        """One `driver` log line per warning or error."""
        try:
            self.session.log("driver", level=record.levelname.lower(), source=record.name,
                             message=record.getMessage())
        except Exception:
            self.handleError(record)
