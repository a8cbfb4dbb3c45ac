"""What the views show, read from a session on a worker thread (no Qt): snapshot, plan, results, thumbnails."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.acquisition.planning import PlanOutcome, plan_range, replan
from app.gui.imaging import auto_exposure, tone_map
from app.gui.steps import Step, session_steps
from app.methods.method_report import MethodReport
from app.session.store import REPORT, RESULTS_DIR, Session
from estimation.core.rig import RigConfig
from estimation.core.surface import range_to_mesh
from estimation.planning.planner import PlannerConfig

THUMBS = 12
LOG_LINES = 200


@dataclass(frozen=True)
class Thumb:
    """One capture as a display image (uint8 [H, W, 3], row 0 at the bottom)."""

    lamp: int
    rgb: np.ndarray


@dataclass(frozen=True)
class Snapshot:
    """A session as the views show it: summary, checklist, range and normals, last captures, reports, log."""

    path: Path
    info: dict
    steps: list[Step]
    rig: RigConfig
    range_image: np.ndarray | None
    normals: np.ndarray | None
    thumbs: list[Thumb]
    reports: dict[str, MethodReport]
    log: list[dict] = field(default_factory=list)

    @property
    def summary(self) -> str:
        """Object, scene and size in a few words."""
        i = self.info
        scene = f", scene {i['scene']}" if i.get("scene") else ""
        operator = f", operator {i['operator']}" if i.get("operator") else ""
        return f"{i['object']}{scene}, {i['size'][0]} x {i['size'][1]}{operator}"


def open_session(path: str | Path) -> Session:
    """A session, with or without its range scan yet; a damaged capture is not done (captured again), as on resume."""
    return Session.open(path, require_range=False, damaged_ok=True)


def thumb(session: Session, lamp: int) -> Thumb:
    """A capture tone-mapped on its own exposure."""
    rgb = session.read_capture(lamp)
    return Thumb(lamp, tone_map(rgb, auto_exposure(rgb)))


def _last_captures(session: Session) -> list[int]:
    """The captured lamps in capture order (manifest time stamps), newest last."""
    lamps = [p for p in session.captured_lamps() if p not in session.damaged_captures()]
    return sorted(lamps, key=lambda p: (session.capture_entry(p) or {}).get("captured", ""))[-THUMBS:]


def snapshot(path: str | Path) -> Snapshot:
    """Everything the views show of a session except the plan and the parameter maps."""
    s = open_session(path)
    info = s.info()
    r = n = None
    if info["range"]:
        r = s.read_range()
        n = range_to_mesh(r, s.rig).pixel_normals()
    reports = {m: MethodReport.from_json(s.read_results(m).report, source=str(s.path / RESULTS_DIR / m / REPORT))
               for m in info["results"]}
    return Snapshot(Path(path), info, session_steps(info), s.rig, r, n, [thumb(s, p) for p in _last_captures(s)],
                    reports, s.read_log()[-LOG_LINES:])


@dataclass(frozen=True)
class PlanPair:
    """The planner's own outcome (the reference for edits) and what the session records (maybe edited)."""

    planner: PlanOutcome
    recorded: PlanOutcome | None


def plan_view_data(path: str | Path, cfg: PlannerConfig) -> PlanPair | None:
    """Plan the session's range scan (without recording it) and the coverage of its recorded lamps."""
    s = open_session(path)
    if not (s.path / "range.exr").is_file():
        return None
    outcome = plan_range(s.read_range().astype(np.float64), s.rig, cfg)
    outcome.report["source"] = {"session": str(s.path)}
    if not s.plan:
        return PlanPair(outcome, None)
    if s.plan == outcome.report["selected"]:
        return PlanPair(outcome, outcome)
    return PlanPair(outcome, replan(outcome, s.plan, cfg))


def log_text(record: dict) -> tuple[str, bool]:
    """A log.jsonl record as one line, and whether it is a fault."""
    fields = ", ".join(f"{k}={v}" for k, v in record.items() if k not in ("t", "event"))
    event = record.get("event", "?")
    fault = "fail" in event or "error" in event or record.get("level") in ("warning", "error")
    return f"{record.get('t', '')[11:19]} [session log] {event}{': ' + fields if fields else ''}", fault
