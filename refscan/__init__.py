"""refscan's public Python API: sessions, simulation, planning, methods I-III, and method I on arrays of any rig.

Everything a script needs is listed in `__all__` and documented in docs/api.md (written from these docstrings by
`python -m refscan.apidoc`); every other name in the packages app/, drivers/, estimation/ and sim/ may change.

    import refscan
    s = refscan.simulate("duck-session", "duck", [5, 17, 29, 41], rows=64, cols=64)
    results = refscan.estimate(s, ["local", "photon"])
    results["photon"].params["rho_d"]        # [rows, cols, 3]; results["photon"].report is its MethodReport
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.acquisition.planning import PlanOutcome, load_planner_config, plan_range
from app.acquisition.simulate import SimOptions, parse_lamps, simulate_session
from app.configs import rig_for
from app.methods.events import EstimationEvent, EstimationSink
from app.methods.export import FORMATS, ExportResult, export_session
from app.methods.method_report import MethodReport
from app.methods.pipeline import (
    METHODS,
    EstimationConfig,
    estimate_session,
    load_estimation_config,
    parse_methods,
    with_variant,
)
from app.session.store import REPORT, Session, SessionError
from estimation.core.observe import observations_from_arrays
from estimation.core.rig import SensorConfig
from estimation.core.states import (
    ESTIMATED,
    NOTE_LOBE_FROM_NEIGHBOURS,
    NOTE_LOBE_OF_MATERIAL,
    NOTE_LOW_NORMAL_CONFIDENCE,
    NOTE_NAMES,
    STATE_NAMES,
    diffuse_state,
    overall_state,
    specular_state,
)
from estimation.local import LocalConfig, LocalResult, estimate_local
from estimation.planning.planner import PlannerConfig
from sim.scenes import SCENE_NAMES

__all__ = [
    "ESTIMATED", "NOTE_LOBE_FROM_NEIGHBOURS", "NOTE_LOBE_OF_MATERIAL", "NOTE_LOW_NORMAL_CONFIDENCE", "NOTE_NAMES",
    "STATE_NAMES", "diffuse_state", "overall_state", "specular_state",
    "EXPORT_FORMATS", "ExportResult", "export",
    "EstimationConfig", "EstimationEvent", "LocalConfig", "LocalResult", "MethodReport", "MethodResult",
    "PlanOutcome", "PlannerConfig", "SCENE_NAMES", "SensorConfig", "Session", "SessionError", "estimate",
    "estimate_local_arrays", "load_estimation_config", "load_planner_config", "method_names", "open_session",
    "plan", "read_results", "simulate",
]


@dataclass(frozen=True)
class MethodResult:
    """One method's result on a session: parameter maps [rows, cols(, 3)], flags [rows, cols] and its report."""

    method: str
    params: dict[str, np.ndarray]     # rho_d, rho_s [R, C, 3]; sigma [R, C]; extra maps a method writes
    flags: np.ndarray                 # uint32 state and note bits (estimation/core/states.py, docs/estimation.md)
    report: MethodReport


def method_names() -> list[str]:
    """The estimation methods this installation runs: local (I), radiosity (II), photon (III)."""
    return list(METHODS)


def open_session(path: str | Path, *, require_range: bool = True) -> Session:
    """Open and validate a recorded session directory (docs/session-format.md)."""
    return Session.open(path, require_range=require_range)


def simulate(out: str | Path, scene: str, lamps: Sequence[int] | str = "all", *, rows: int | None = None,
             cols: int | None = None, rig: str | Path | None = None, spp: int = 16, bounces: int = 3,
             noise: str = "default", seed: int = 0, held_out: Sequence[int] = (), operator: str | None = None,
             notes: str | None = None, renderer: str = "refscan") -> Session:
    """Render a built-in scene (SCENE_NAMES) into a new session at `out`, as `refscan simulate` does (renderer:
    refscan's own path tracer, or "mitsuba" with the optional extra)."""
    shape = rig_for(rig, rows, cols)
    chosen = parse_lamps(lamps, shape.n_lamps) if isinstance(lamps, str) else [int(p) for p in lamps]
    options = SimOptions(spp=spp, bounces=bounces, noise=noise, seed=seed, renderer=renderer)
    return simulate_session(out, scene, chosen, shape, options, [int(p) for p in held_out], operator=operator,
                            notes=notes)


def plan(session: Session, *, config: PlannerConfig | None = None, record: bool = False) -> PlanOutcome:
    """Plan the lamps from the session's range scan (section 2.3); with record, write them as its [plan]."""
    outcome = plan_range(session.read_range().astype(np.float64), session.rig, config or load_planner_config())
    if record:
        session.set_plan(list(outcome.report["selected"]))
    return outcome


def estimate(session: Session, methods: Sequence[str] = ("local",), *, config: EstimationConfig | None = None,
             variant: str | None = None, events: EstimationSink | None = None,
             cancel: threading.Event | None = None) -> dict[str, MethodResult]:
    """Run the methods (names or I, II, III) on a session as `refscan estimate` does; results by method name.

    config: an EstimationConfig (default configs/estimation.toml); variant: paper, robust or joint, as --variant;
    events: a callable receiving each EstimationEvent; cancel: set it to stop at the next stage.
    """
    names = parse_methods(",".join(methods))
    cfg = with_variant(config or load_estimation_config(), variant)
    estimate_session(session, names, cfg, events=events, cancel=cancel)
    return {m: read_results(session, m) for m in names}


def read_results(session: Session, method: str) -> MethodResult:
    """A method's recorded result in a session (results/<method>/)."""
    res = session.read_results(method)
    source = str(session.results_dir(method) / REPORT)
    return MethodResult(method, res.params, res.flags, MethodReport.from_json(res.report, source=source))


EXPORT_FORMATS = FORMATS


def export(session: Session, method: str, format: str, out: str | Path, *, lamp: int | None = None,  # noqa: A002
           column: int = 0, upright: bool = False) -> ExportResult:
    """Write a method's result with the range-derived surface as ply, obj, gltf or mitsuba into the new folder
    `out` (never overwritten), as `refscan export` does (docs/export.md)."""
    return export_session(session, method, format, out, lamp=lamp, column=column, upright=upright)


def estimate_local_arrays(points: np.ndarray, normals: np.ndarray, view: np.ndarray, lamp_positions: np.ndarray,
                          images: np.ndarray, *, intensity: float | np.ndarray = 1.0,
                          shadowed: np.ndarray | None = None, reliable_normals: np.ndarray | None = None,
                          theta_th1_deg: float = 60.0,
                          theta_th2_deg: float = 20.0, sensor: SensorConfig | None = None,
                          config: LocalConfig | None = None) -> LocalResult:
    """Method I (section 3, eqs. 5-7) on arrays from any rig, no session or rig needed.

    points, unit normals and unit view vectors (surface to camera) [N, 3] in metres; lamp_positions [P, N, 3]:
    where each lamp was when each point was imaged (a fixed lamp repeats its position); images [P, N, 3]: the
    recorded values; intensity [P] or a scalar: each lamp's radiant intensity in the images' units; shadowed
    [P, N] (None: nothing cast a shadow); reliable_normals [N]: the points whose normal may be trusted (refscan
    uses only points inside its range grid, not on a depth edge; None: all); theta_th1/2: the T_diff / T_both
    thresholds of eqs. 3-4; sensor: how a recorded value relates to radiance (gain, saturation, noise; default
    RIG.md's); config: method I's knobs (default configs/estimation.toml's [local]). Per point: rho_d, rho_s,
    sigma, their states and notes: the fit alone, without a session's steps on its image grid (the 3.2 fill,
    lobes from neighbours or the material, low-confidence normals' face fill).
    """
    obs = observations_from_arrays(points, normals, view, lamp_positions, intensity=intensity, shadowed=shadowed,
                                   reliable=reliable_normals, theta_th1=np.radians(theta_th1_deg),
                                   theta_th2=np.radians(theta_th2_deg))
    images = np.asarray(images, np.float32)
    if images.shape != (*obs.cos_d.shape, 3):
        raise ValueError(f"images must be [P, N, 3] = {(*obs.cos_d.shape, 3)}; got {images.shape}")
    return estimate_local(obs, images, sensor or SensorConfig(), config or load_estimation_config().local)
