"""One acquisition over connected lab devices: range scan -> plan -> per lamp: on, scan, check, store, off.

Every completed step is recorded before the next begins (range.exr, [plan], each [captures.lamp_XXX] with
its sha256 in session.toml; one log.jsonl line per step), so `acquire` on a session that was interrupted at
any point -- exception, abort flag, Ctrl-C, kill -9 -- continues where it stopped and captures only the lamps
that are not stored and verified. Every exit path switches all lamps off. See docs/acquisition.md.
"""

from __future__ import annotations

import logging
import statistics
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.acquisition.config import AcquisitionConfig
from app.acquisition.devices import LabDevices
from app.acquisition.events import AcquisitionEvent, EventSink, Stage, ignore
from app.acquisition.image_check import ImageRejected, check_lit_lamps, check_range, check_texture
from app.acquisition.planning import load_planner_config, log_fields, plan_range
from app.session.exr import ExrError, read_exr
from app.session.store import RANGE, Session
from drivers.digitizer import ScanKind
from drivers.errors import DeviceBusy, DeviceError, DeviceFault, ImageError, ReadbackMismatch
from estimation.planning.planner import PlannerConfig

log = logging.getLogger(__name__)
DRIVER_LOGGER = "drivers"
# What a new try of a capture may clear: a digitizer or relay-board fault reply, a bad drop-folder file, coils
# that read back wrong (a stuck relay fails again on the next try's read-back and ends the session).
RETRYABLE = (DeviceFault, ImageError, ReadbackMismatch)


class AcquisitionError(RuntimeError):
    """An acquisition step failed: `device: step: detail`, with every lamp switched off."""

    def __init__(self, device: str, step: str, detail: str) -> None:
        self.device, self.step, self.detail = device, step, detail
        super().__init__(f"{device}: {step}: {detail}")


class AcquisitionAborted(AcquisitionError):
    """The abort flag was set; lamps are off and the session can be resumed."""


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
    """What one acquire() call did."""

    captured: list[int] = field(default_factory=list)
    reused: list[int] = field(default_factory=list)
    range_reused: bool = False
    plan_report: dict | None = None
    timings: list[LampTiming] = field(default_factory=list)
    seconds: float = 0.0

    def overhead_median(self) -> float | None:
        """Median acquisition overhead per captured lamp, s (None if nothing was captured)."""
        return statistics.median(t.overhead_s for t in self.timings) if self.timings else None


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
    """Finish the session's acquisition (all of it, or what an interrupted run left); lamps off on every exit."""
    run = _Run(session, devices, config or AcquisitionConfig(), planner or load_planner_config(),
               events or ignore, abort or threading.Event(), dict(capture_meta or {}))
    return run.execute()


class _Run:
    """The state of one acquire() call."""

    def __init__(self, session: Session, devices: LabDevices, config: AcquisitionConfig, planner: PlannerConfig,
                 sink: EventSink, abort: threading.Event, meta: dict) -> None:
        self.session, self.devices, self.config, self.planner = session, devices, config, planner
        self.sink, self.abort, self.meta = sink, abort, meta
        self.dig, self.bank = devices.digitizer, devices.lamp_bank
        self.shape = (session.rig.n_rows, session.rig.n_cols)
        self.result = AcquisitionResult()
        self.step = "start"
        self.k = self.n = 0
        self.scan_s = 0.0
        self.t0 = time.perf_counter()

    # ------------------------------------------------------------------ flow
    def execute(self) -> AcquisitionResult:
        """Run every remaining step; on any failure switch lamps off, log it, and raise."""
        handler = _SessionLogHandler(self.session)
        logging.getLogger(DRIVER_LOGGER).addHandler(handler)
        try:
            self.session.log("acquisition_started", **self.devices.describe())
            self._emit(Stage.CONNECT, f"connected to {self.dig.device} and {self.bank.device}")
            self._range()
            self._plan()
            self._captures()
            self._finish()
            return self.result
        except AcquisitionAborted as exc:
            self._stopped(exc, "acquisition_aborted", Stage.ABORTED)
            raise
        except KeyboardInterrupt as exc:
            self._stopped(exc, "acquisition_aborted", Stage.ABORTED)
            raise
        except DeviceError as exc:
            err = AcquisitionError(exc.device, f"{self.step}: {exc.step}", exc.detail)
            self._stopped(err, "acquisition_failed", Stage.FAILED)
            raise err from exc
        except ImageRejected as exc:
            err = AcquisitionError(self.dig.device, f"{self.step}: check image", str(exc))
            self._stopped(err, "acquisition_failed", Stage.FAILED)
            raise err from exc
        except BaseException as exc:
            self._stopped(exc, "acquisition_failed", Stage.FAILED)
            raise
        finally:
            logging.getLogger(DRIVER_LOGGER).removeHandler(handler)

    def _range(self) -> None:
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

    def _plan(self) -> None:
        """Plan the lamps from the stored range image (skipped if the session already has a plan)."""
        if self.session.plan:
            self.session.log("plan_reused", selected=self.session.plan)
            self._emit(Stage.PLAN, f"plan already recorded: {len(self.session.plan)} lamps")
            return
        self.step = "plan"
        self._check_abort()
        self._emit(Stage.PLAN, "planning the lamps")
        outcome = plan_range(self.session.read_range(), self.session.rig, self.planner)
        self.session.set_plan(list(outcome.report["selected"]))
        self.session.log("plan", **log_fields(outcome.report))
        self.result.plan_report = outcome.report
        self._emit(Stage.PLAN, f"planned {len(self.session.plan)} lamps")

    def _captures(self) -> None:
        """Capture every planned (then held-out) lamp that is not stored and verified."""
        wanted = self.session.plan + [p for p in self.session.held_out if p not in self.session.plan]
        todo = self.session.pending_lamps()
        self.result.reused = [p for p in wanted if p not in todo]
        self.n, self.k = len(wanted), len(self.result.reused)
        if self.result.reused:
            self.session.log("captures_reused", lamps=self.result.reused)
        for lamp in todo:
            self._capture(lamp)
            self.k += 1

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

    def _finish(self) -> None:
        """Every lamp off (verified), the closing log line and event."""
        self.step = "finish"
        self.bank.all_off()
        self.result.seconds = time.perf_counter() - self.t0
        median = self.result.overhead_median()
        self.session.log("acquisition_finished", captured=self.result.captured, reused=self.result.reused,
                         seconds=round(self.result.seconds, 3),
                         overhead_s_median=None if median is None else round(median, 4))
        self._emit(Stage.DONE, f"{len(self.result.captured)} captured, {len(self.result.reused)} already stored")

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

    def _stopped(self, exc: BaseException, event: str, stage: Stage) -> None:
        """Failure path: lamps off (best effort), the log line, the final event; never raises."""
        try:
            self.bank.all_off()
        except BaseException as off:  # the bank's own emergency-off already ran; report and go on
            log.error("%s: all off after %s failed: %s", self.bank.device, type(exc).__name__, off)
        detail = "interrupted (Ctrl-C)" if isinstance(exc, KeyboardInterrupt) else str(exc) or type(exc).__name__
        try:
            self.session.log(event, step=self.step, error=detail, kind=type(exc).__name__,
                             device=getattr(exc, "device", None))
        except Exception as log_exc:
            log.error("could not log %s: %s", event, log_exc)
        try:
            self._emit(stage, detail)
        except Exception as sink_exc:
            log.error("event sink failed on %s: %s", stage, sink_exc)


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
