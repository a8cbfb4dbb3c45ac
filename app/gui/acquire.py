"""The GUI's acquisition steps: the range scan on its own, then app.acquisition.run.acquire for the captures.

acquire() runs every remaining step of a session (range, plan, captures) and reuses what is recorded, so
the Capture button calls it after the operator has scanned and planned (and perhaps edited the plan).
The range scan alone is the same step acquire() takes first, kept here because acquire() has no way to
stop after it; it uses the same checks (app.acquisition.image_check), session writes, log line and events.
"""

from __future__ import annotations

import contextlib
import threading
import time

from app.acquisition.events import AcquisitionEvent, EventSink, Stage
from app.acquisition.image_check import ImageRejected, check_range
from app.acquisition.planning import load_planner_config
from app.acquisition.run import AcquisitionAborted, AcquisitionError, AcquisitionResult, acquire
from app.gui.lab_link import LabLink
from app.session.exr import ExrError, read_exr
from app.session.store import TRUTH, Session
from drivers.digitizer import ScanKind
from drivers.errors import DeviceError


def ready_for(session: Session, link: LabLink) -> None:
    """Point a simulated turntable at the session (its rig and scene) and record its ground truth once."""
    link.use_session(session)
    if link.turntable is not None and not (session.path / TRUTH).is_file():
        session.write_truth(*link.turntable.truth())


def scan_range(session: Session, link: LabLink, events: EventSink, abort: threading.Event) -> None:
    """Range scan with every lamp off, checked and stored as range.exr (lamps off afterwards, also on error)."""
    dig, bank = link.devices.digitizer, link.devices.lamp_bank
    t0 = time.perf_counter()

    def emit(stage: Stage, message: str, percent: int | None = None) -> None:
        events(AcquisitionEvent(stage, message, percent=percent, seconds=time.perf_counter() - t0))

    def progress(percent: int) -> None:
        if abort.is_set():
            raise AcquisitionAborted("acquisition", "range scan", "aborted")
        emit(Stage.RANGE, f"range {percent}%", percent)

    try:
        ready_for(session, link)
        bank.all_off()
        emit(Stage.RANGE, "range scan", 0)
        path = dig.scan(ScanKind.RANGE, progress=progress)
        channels, header = read_exr(path)
        if "r" not in channels:
            raise ImageRejected(f"{path.name} has no channel r")
        check_range(channels["r"], (session.rig.n_rows, session.rig.n_cols))
        session.write_range(channels["r"])
        session.log("range_scanned", scan_file=path.name, scan_id=header.get("scan_id"),
                    seconds=round(time.perf_counter() - t0, 4))
        emit(Stage.DONE, "range scan stored")
    except DeviceError as exc:
        emit(Stage.FAILED, str(exc))
        raise AcquisitionError(exc.device, f"range scan: {exc.step}", exc.detail) from exc
    except (ImageRejected, ExrError) as exc:
        emit(Stage.FAILED, str(exc))
        raise AcquisitionError(dig.device, "range scan: check image", str(exc)) from exc
    except AcquisitionAborted as exc:
        emit(Stage.ABORTED, str(exc))
        raise
    finally:
        with contextlib.suppress(DeviceError):
            bank.all_off()


def capture(session: Session, link: LabLink, events: EventSink, abort: threading.Event) -> AcquisitionResult:
    """Everything the session still lacks (the planned captures, usually), through app.acquisition.run.acquire."""
    ready_for(session, link)
    meta = link.render_table() if link.simulated else {}
    return acquire(session, link.devices, link.spec.acquisition, planner=load_planner_config(), events=events,
                   abort=abort, capture_meta=meta)
