"""`refscan scan`: create (or resume) a session, run it in the lab, show the progress.

prepare() checks everything the user asked for and touches nothing; run() starts the simulated lab if the lab
TOML is simulated, connects the devices, creates the session (or reopens it) and calls app.acquisition.run.acquire.
A session records what it was scanned with ([acquisition] lab, [session] scene and seed, [render]), so
`refscan scan --resume DIR` needs nothing else.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

from app.acquisition.devices import LabSpec, connect_devices, load_lab, open_lab
from app.acquisition.errors import AcquisitionError, Interrupted
from app.acquisition.events import EventSink
from app.acquisition.planning import load_planner_config
from app.acquisition.run import AcquisitionResult, acquire
from app.acquisition.simulate import SimOptions
from app.acquisition.turntable import SimTurntable
from app.configs import configs_dir, rig_for
from app.image_size import check_sides
from app.session.atomic import is_temp_file
from app.session.store import MANIFEST, TRUTH, Session, SessionError
from estimation.core.rig import RigConfig
from estimation.planning.planner import PlannerConfig

DEFAULT_LAB = "lab-sim.toml"
DEFAULT_SCENE = "duck"
RENDER_DEFAULTS = MappingProxyType({"spp": 16, "bounces": 3, "noise": "default", "range_noise": 0.0})


@dataclass(frozen=True)
class ScanRequest:
    """What the command line asked for; None = not given (defaults, or the recorded value on resume)."""

    out: Path
    lab: str | None = None
    resume: bool = False
    scene: str | None = None
    object_name: str | None = None
    rig: str | None = None
    rows: int | None = None
    cols: int | None = None
    seed: int | None = None
    spp: int | None = None
    bounces: int | None = None
    noise: str | None = None
    range_noise: float | None = None      # None: the lab's [sim] range_noise
    held_out: tuple[int, ...] | None = None
    planner_config: str | None = None
    operator: str | None = None
    notes: str | None = None


@dataclass(frozen=True)
class ScanSetup:
    """A checked request: the lab, the rig, the turntable's scene, and the session to resume (if any)."""

    out: Path
    lab: LabSpec
    rig: RigConfig
    scene: str | None
    object_name: str
    options: SimOptions | None
    held_out: tuple[int, ...]
    planner: PlannerConfig
    session: Session | None
    clear_debris: bool = False
    planner_path: str | None = None
    operator: str | None = None     # a new session's operator; on resume, who runs this run (logged as resumed_by)
    notes: str | None = None


def prepare(request: ScanRequest) -> ScanSetup:
    """Check the request against the lab config and (on --resume) the recorded session; no side effects."""
    check_request(request)
    out = Path(request.out)
    if request.resume:
        if not (out / MANIFEST).is_file():
            raise SessionError(nothing_to_resume(out))
        return _prepare_resume(request, Session.open(out, require_range=False, damaged_ok=True))
    return _prepare_new(request, clear_debris=_check_new_out(out))


def _check_new_out(out: Path) -> bool:
    """A new session's directory is absent, empty, or holds only leftovers of an interrupted first write (True:
    they are moved aside when the session is created)."""
    debris = _only_debris(out)
    if out.exists() and not out.is_dir():
        raise SessionError(f"session {out}: exists and is not a directory; choose another --out")
    if out.is_dir() and any(out.iterdir()) and not debris:
        if (out / MANIFEST).is_file():
            raise SessionError(f"session {out}: a non-empty directory already exists; finish it with "
                               f"`refscan scan --resume {out}` or choose another --out")
        raise SessionError(f"session {out}: a non-empty directory that is not a session already exists (no "
                           f"{MANIFEST}; it holds: {_listing(out)}); choose another --out")
    return debris


def nothing_to_resume(out: Path) -> str:
    """Why `--resume out` is refused when out has no session.toml: what the directory holds, and what to run."""
    again = f"start the session with: refscan scan --out {out} and the options of the first run"
    if not out.exists():
        return f"session {out}: nothing to resume: the directory does not exist (nothing was recorded); {again}"
    if not out.is_dir():
        return f"session {out}: nothing to resume: it is a file, not a session directory"
    if not any(out.iterdir()):
        return f"session {out}: nothing to resume: the directory is empty (no {MANIFEST}); {again}"
    if _only_debris(out):
        return (f"session {out}: nothing to resume: no {MANIFEST}, only leftovers of an interrupted first write "
                f"({_listing(out)}); {again} (the leftovers are moved aside, never deleted)")
    return (f"session {out}: has no {MANIFEST}, so it cannot be resumed (it holds: {_listing(out)}); start a new "
            "session with: refscan scan --out ANOTHER_DIR")


def next_step(out: Path) -> str:
    """The hint after a failed scan: resume what was recorded, or run again when nothing was (no session.toml)."""
    if (Path(out) / MANIFEST).is_file():
        return f"continue with: refscan scan --resume {out}"
    return f"nothing was recorded in {out}; fix the cause and run the same refscan scan --out {out} again"


# How many entries of a directory a message names before it says how many more there are (one readable line).
LISTED_ENTRIES = 8


def _listing(out: Path) -> str:
    """The names in a directory, sorted, folders with a trailing '/', at most LISTED_ENTRIES of them."""
    names = sorted(e.name + ("/" if e.is_dir() else "") for e in out.iterdir())
    more = len(names) - LISTED_ENTRIES
    return ", ".join(names[:LISTED_ENTRIES]) + (f", ... ({more} more)" if more > 0 else "")


def check_request(request: ScanRequest) -> None:
    """The numbers of a request, before anything else: sizes, spp >= 1, bounces >= 0, seed >= 0 (0 is a value)."""
    check_sides(request.rows, request.cols)
    sim_options(request.spp, request.bounces, request.noise, request.seed, request.range_noise)


def _only_debris(out: Path) -> bool:
    """True when `out` holds nothing but temp files of an interrupted first write."""
    entries = list(out.iterdir()) if out.is_dir() else []
    return bool(entries) and all(is_temp_file(e) for e in entries)


def sim_options(spp: int | None, bounces: int | None, noise: str | None, seed: int | None,
                range_noise: float | None = None) -> SimOptions:
    """Render options of the simulated digitizer, the defaults filling what was not given."""
    given = {"spp": spp, "bounces": bounces, "noise": noise, "range_noise": range_noise}
    return SimOptions(seed=0 if seed is None else seed,
                      **{k: v if given[k] is None else given[k] for k, v in RENDER_DEFAULTS.items()})


def _prepare_new(request: ScanRequest, clear_debris: bool) -> ScanSetup:
    """A new session's setup from the request and the defaults."""
    lab = load_lab(request.lab or configs_dir() / DEFAULT_LAB)
    rig = rig_for(request.rig, request.rows, request.cols)
    if lab.simulated:
        scene = request.scene or DEFAULT_SCENE
        range_sd = request.range_noise if request.range_noise is not None else lab.sim.range_noise
        options: SimOptions | None = sim_options(request.spp, request.bounces, request.noise, request.seed, range_sd)
    else:
        for flag in ("scene", "seed", "spp", "bounces", "noise", "range_noise"):
            if getattr(request, flag) is not None:
                raise ValueError(f"--{flag.replace('_', '-')} only applies to a simulated lab; "
                                 f"{lab.path} drives real hardware")
        scene, options = None, None
    held = _check_held_out(request.held_out or (), rig)
    name = request.object_name or scene or "object"
    return ScanSetup(Path(request.out), lab, rig, scene, name, options, held,
                     load_planner_config(request.planner_config), None, clear_debris, request.planner_config,
                     request.operator, request.notes)


def _prepare_resume(request: ScanRequest, session: Session) -> ScanSetup:
    """A resumed session's setup: what it recorded, with the request checked against it."""
    recorded = session.manifest
    acq = recorded.get("acquisition", {})
    lab_path = request.lab or acq.get("lab")
    if not lab_path:
        raise SessionError(f"session {session.path}: no [acquisition] lab recorded; pass --lab")
    lab = load_lab(lab_path)
    render = recorded.get("render", {})
    options = _recorded_options(session, render) if lab.simulated else None
    given = {"scene": (request.scene, session.scene), "seed": (request.seed, session.seed),
             "rows": (request.rows, session.rig.n_rows), "cols": (request.cols, session.rig.n_cols),
             "held-out": (list(request.held_out) if request.held_out is not None else None, session.held_out),
             **{k: (getattr(request, k), render.get(k)) for k in RENDER_DEFAULTS}}
    for flag, (asked, have) in given.items():
        if flag == "range_noise" and have is None:
            have = RENDER_DEFAULTS["range_noise"]   # recorded before range noise existed: exact ranges
        if asked is not None and asked != have:
            raise ValueError(f"--{flag.replace('_', '-')} {asked} differs from the session's recorded {have!r} "
                             f"({session.path})")
    if request.rig is not None:
        raise ValueError("--rig cannot change on --resume: the session records its rig")
    if request.notes is not None:
        raise ValueError("--notes are recorded when a session is created; they cannot be given on --resume")
    if lab.simulated and session.scene is None:
        raise SessionError(f"session {session.path}: recorded without a scene; it cannot resume in a simulated lab")
    planner_path = request.planner_config or acq.get("planner_config")
    return ScanSetup(session.path, lab, session.rig, session.scene, session.object_name, options,
                     tuple(session.held_out), load_planner_config(planner_path), session, planner_path=planner_path,
                     operator=request.operator)


def _recorded_options(session: Session, render: dict) -> SimOptions:
    """The render options a session recorded (refscan scan's defaults where it recorded none)."""
    try:
        return SimOptions(seed=session.seed or 0, **{k: render.get(k, v) for k, v in RENDER_DEFAULTS.items()})
    except (TypeError, ValueError) as exc:
        raise SessionError(f"session {session.path}: its recorded [render]/seed cannot be rendered ({exc}); "
                           "it cannot be resumed: start a new session with refscan scan --out ANOTHER_DIR") from None


def _check_held_out(lamps: tuple[int, ...], rig: RigConfig) -> tuple[int, ...]:
    """Held-out lamp indices on the rig, distinct."""
    bad = [p for p in lamps if not 0 <= p < rig.n_lamps]
    if bad:
        raise ValueError(f"--held-out: {bad} not in 0..{rig.n_lamps - 1}")
    return tuple(dict.fromkeys(lamps))


def run(setup: ScanSetup, events: EventSink | None = None, abort: threading.Event | None = None,
        **sim_overrides: Any) -> tuple[Session, AcquisitionResult]:
    """Start the lab, connect, create or reopen the session, and acquire it; every lamp is switched off and read back
    on every exit. The last read-back (the devices' close) is the result's `lamps`, or the `lamps` of the
    AcquisitionError / Interrupted that leaves (None only when the lamp bank was never reached)."""
    turntable = SimTurntable(setup.scene, setup.rig, setup.options) if setup.options and setup.scene else None
    with open_lab(setup.lab, turntable, **sim_overrides) as lab_config:
        devices = connect_devices(lab_config)
        try:
            with devices:
                session = setup.session or _create(setup)
                if setup.session is not None and setup.operator:
                    session.log("resumed_by", operator=setup.operator)
                if turntable is not None and not (session.path / TRUTH).is_file():
                    session.write_truth(*turntable.truth())
                meta = _render_table(setup.options) if setup.options else {}
                result = acquire(session, devices, setup.lab.acquisition, planner=setup.planner, events=events,
                                 abort=abort, capture_meta=meta)
        except (AcquisitionError, Interrupted) as exc:
            exc.lamps = devices.lamps or exc.lamps
            raise
    result.lamps = devices.lamps or result.lamps
    return session, result


def _create(setup: ScanSetup) -> Session:
    """The new session, recording what it is scanned with."""
    extra: dict[str, dict] = {"acquisition": {"lab": str(setup.lab.path), "simulated": setup.lab.simulated}}
    if setup.planner_path:
        extra["acquisition"]["planner_config"] = str(Path(setup.planner_path).resolve())
    if setup.options is not None:
        extra["render"] = _render_table(setup.options)
    return Session.create(setup.out, setup.rig, setup.object_name, scene=setup.scene,
                          seed=setup.options.seed if setup.options else None, held_out=list(setup.held_out or ()),
                          extra=extra, operator=setup.operator, notes=setup.notes, overwrite=setup.clear_debris)


def _render_table(options: SimOptions) -> dict:
    """How the simulated digitizer renders: the [render] table and each capture's metadata."""
    return options.render_table()


def format_summary(session: Session, result: AcquisitionResult) -> str:
    """What the scan did, in one or two lines."""
    median = result.overhead_median()
    overhead = f", acquisition overhead {median:.3f} s/lamp (median)" if median is not None else ""
    return (f"scanned session {session.path} ({session.rig.n_rows}x{session.rig.n_cols}): "
            f"{len(result.captured)} captured, {len(result.reused)} already stored, "
            f"{result.seconds:.1f} s{overhead}")
