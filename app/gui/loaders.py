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
    lamps = session.intact_lamps()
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


# The step of the acquisition each log.jsonl event belongs to (docs/acquisition.md, "Log"); others: "session".
LOG_STEPS = {
    "range_scanned": "range", "range_reused": "range", "plan": "plan", "plan_reused": "plan", "plan_edited": "plan",
    "lamp_on": "capture", "texture_scanned": "capture", "capture_stored": "capture", "lamp_off": "capture",
    "capture_retry": "capture", "captures_reused": "capture", "capture_set_aside": "capture",
    "acquisition_started": "run", "acquisition_finished": "run", "acquisition_aborted": "run",
    "acquisition_failed": "run", "driver": "device",
}
SHORT_HASH = 8          # hex digits of a sha256 a log line shows (enough to tell captures apart by eye)
LIST_ITEMS = 8          # items of a list a log line shows before "... (n more)"


def log_text(record: dict) -> tuple[str, bool]:
    """A log.jsonl record as one readable line (time, step, lamp, what happened; short hashes), and whether it is a
    fault."""
    event = str(record.get("event", "?"))
    lamp = f"lamp {record['lamp']}" if "lamp" in record else ""
    if "k" in record and "n" in record:
        lamp += f" ({record['k']} of {record['n']})"
    fields = ", ".join(_log_field(k, v) for k, v in record.items() if k not in ("t", "event", "lamp", "k", "n"))
    fault = "fail" in event or "error" in event or record.get("level") in ("warning", "error")
    what = event.replace("_", " ") + (f": {fields}" if fields else "")
    return f"{str(record.get('t', ''))[11:19]}  {LOG_STEPS.get(event, 'session'):<8} {lamp:<14} {what}", fault


def _log_field(key: str, value: object) -> str:
    """'seconds 0.0549' -> 'in 0.055 s', 'scan_s 0.05' -> 'scan 0.05 s', others 'name value'."""
    if isinstance(value, (int, float)) and not isinstance(value, bool) and (key == "seconds" or key.endswith("_s")):
        return f"{'in' if key == 'seconds' else key[:-2].replace('_', ' ')} {value:.3g} s"
    return f"{key.replace('_', ' ')} {_log_value(key, value)}"


def _log_value(key: str, value: object) -> str:
    """One field of a log record as a reader wants it: a sha256 shortened, a float rounded, a long list cut."""
    if isinstance(value, str) and "sha256" in key and len(value) == 64:
        return value[:SHORT_HASH]
    if isinstance(value, float):
        return f"{value:.3g}"
    if isinstance(value, list) and len(value) > LIST_ITEMS:
        return f"{', '.join(map(str, value[:LIST_ITEMS]))} ... ({len(value) - LIST_ITEMS} more)"
    if isinstance(value, list):
        return ", ".join(map(str, value)) or "none"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} {_log_value(k, v)}" for k, v in value.items()) + "}"
    return str(value)
