"""The GUI's acquisition steps, composed from app.acquisition.run's: scan_range, plan, capture.

The Range button runs the range step alone; the Plan button plans with the operator's choices
(app.acquisition.planning.plan_session); the Capture button runs whatever the session still lacks: the range
step and the plan step if they are missing, then the capture of every pending lamp. Each step is resumable,
stops on the task's cancel token with every lamp off, and raises only app-level errors (AcquisitionError).
"""

from __future__ import annotations

import threading

from app.acquisition import run
from app.acquisition.events import EventSink
from app.acquisition.planning import load_planner_config
from app.acquisition.run import AcquisitionResult
from app.gui.lab_link import LabLink
from app.session.store import RANGE, TRUTH, Session


def ready_for(session: Session, link: LabLink) -> None:
    """Point a simulated turntable at the session (its rig and scene) and record its ground truth once."""
    link.use_session(session)
    if link.turntable is not None and not (session.path / TRUTH).is_file():
        session.write_truth(*link.turntable.truth())


def scan_range(session: Session, link: LabLink, events: EventSink, cancel: threading.Event) -> AcquisitionResult:
    """The range step: range scan with every lamp off, checked and stored as range.exr (reused if recorded)."""
    ready_for(session, link)
    return run.scan_range(session, link.devices, events=events, cancel=cancel)


def capture(session: Session, link: LabLink, events: EventSink, cancel: threading.Event) -> AcquisitionResult:
    """Everything the session still lacks: the range and plan steps if missing, then every pending lamp."""
    ready_for(session, link)
    if not (session.path / RANGE).is_file():
        run.scan_range(session, link.devices, events=events, cancel=cancel)
    if not session.plan:
        run.plan(session, planner=load_planner_config(), events=events, cancel=cancel)
    meta = link.render_table() if link.simulated else {}
    return run.capture(session, link.devices, link.spec.acquisition, events=events, cancel=cancel,
                       capture_meta=meta)
