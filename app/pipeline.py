"""The estimation pipeline: from a recorded session to results/<method>/ with timings and errors."""

from __future__ import annotations

import time
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.config import configs_dir
from app.session import Session
from estimation.fill import fill
from estimation.local import LocalConfig, estimate_local, local_config_from_dict
from estimation.metrics import image_error, parameter_errors
from estimation.observe import Observations, observation_geometry
from estimation.rerender import render_direct
from estimation.states import (
    COLUMN_INTERPOLATED,
    ESTIMATED,
    NO_SURFACE,
    NOT_ESTIMABLE,
    WINDOW_FILLED,
    diffuse_state,
    overall_state,
    pack_flags,
    specular_state,
)
from estimation.surface import GridMesh, range_to_mesh, valid_range

METHOD_ALIASES = {"local": "local", "i": "local", "radiosity": "radiosity", "ii": "radiosity",
                  "photon": "photon", "iii": "photon"}
AVAILABLE = ("local",)


class PipelineError(ValueError):
    """The session or the request cannot be estimated; the message says why."""


@dataclass(frozen=True)
class EstimationConfig:
    """All estimation knobs (configs/estimation.toml), one section per stage."""

    local: LocalConfig = field(default_factory=LocalConfig)


def load_estimation_config(path: str | Path | None = None) -> EstimationConfig:
    """Read configs/estimation.toml (or `path`); sections this pipeline does not use are left to their owners."""
    path = Path(path) if path is not None else configs_dir() / "estimation.toml"
    if not path.is_file():
        if path == configs_dir() / "estimation.toml":
            return EstimationConfig()
        raise PipelineError(f"estimation config: {path} does not exist")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise PipelineError(f"estimation config: {path} is not valid TOML ({e})") from None
    return EstimationConfig(local=local_config_from_dict(data.get("local", {})))


def parse_methods(text: str) -> list[str]:
    """'local,radiosity' or 'I,II' -> canonical method names; unknown or unavailable ones are errors."""
    out = []
    for raw in (t.strip() for t in text.split(",")):
        if not raw:
            continue
        name = METHOD_ALIASES.get(raw.lower())
        if name is None:
            raise PipelineError(f"unknown method {raw!r}; choose from local (I), radiosity (II), photon (III)")
        if name not in AVAILABLE:
            raise PipelineError(f"method {name} is not available yet in this version (available: "
                                f"{', '.join(AVAILABLE)})")
        out.append(name)
    if not out:
        raise PipelineError("no method given")
    return list(dict.fromkeys(out))


@dataclass
class Prepared:
    """What every method shares: the mesh, the observation geometry and the captured values at surface pixels."""

    session: Session
    mesh: GridMesh
    obs: Observations
    images: np.ndarray                  # [P, N, 3] recorded values in the order of obs.lamps
    surface: np.ndarray                 # [R, C] pixels with a usable range value
    wall_s: dict[str, float]
    skipped: list[dict]


def prepare(session: Session) -> Prepared:
    """Load captures, build the grid mesh and the observation geometry of the captured (not held-out) lamps."""
    wall: dict[str, float] = {}
    rig = session.rig
    t0 = time.perf_counter()
    held = set(session.held_out)
    lamps = [p for p in session.captured_lamps() if p not in held]
    missing = [p for p in session.plan if p not in session.captured_lamps()]
    if missing:
        names = ", ".join(f"captures/lamp_{p:03d}.exr" for p in missing)
        raise PipelineError(f"session {session.path}: planned captures missing: {names}")
    if not lamps:
        raise PipelineError(f"session {session.path}: no captures to estimate from")
    rng = session.read_range()
    captures = [session.read_capture(p) for p in lamps]
    wall["load"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    mesh = range_to_mesh(rng, rig)
    wall["mesh"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    obs = observation_geometry(mesh, rig, lamps=np.asarray(lamps))
    wall["observation_geometry"] = time.perf_counter() - t0
    images = np.stack([c.reshape(-1, 3)[obs.pixels] for c in captures]).astype(np.float64)
    skipped = []
    if obs.shadows_skipped:
        skipped.append({"stage": "shadow rays", "why": "the surface has no concave vertex, so no point can "
                        "shadow another"})
    return Prepared(session, mesh, obs, images, valid_range(rng, rig), wall, skipped)


def to_maps(prep: Prepared, values: np.ndarray, fill_value: float = np.nan) -> np.ndarray:
    """Scatter per-point values [N, K] onto the image grid [R, C, K]."""
    r, c = prep.surface.shape
    out = np.full((r * c, values.shape[1]), fill_value)
    out[prep.obs.pixels] = values
    return out.reshape(r, c, values.shape[1])


def _state_map(prep: Prepared, state: np.ndarray) -> np.ndarray:
    r, c = prep.surface.shape
    out = np.where(prep.surface.reshape(-1), NOT_ESTIMABLE, NO_SURFACE).astype(np.uint32)
    out[prep.obs.pixels] = state
    return out.reshape(r, c)


def coverage(flags: np.ndarray) -> dict:
    """Share of surface pixels in each overall state."""
    st = overall_state(flags)
    n = max(1, int((st != NO_SURFACE).sum()))
    return {name: float((st == v).sum() / n) for name, v in (
        ("estimated", ESTIMATED), ("window_filled", WINDOW_FILLED),
        ("column_interpolated", COLUMN_INTERPOLATED), ("not_estimable", NOT_ESTIMABLE))}


def run_local(prep: Prepared, cfg: LocalConfig) -> tuple[dict[str, np.ndarray], np.ndarray, dict]:
    """Method I with fill; returns parameter maps, packed flags and stage timings."""
    wall = {}
    sensor = prep.session.rig.sensor
    t0 = time.perf_counter()

    def fill_points(rho_d: np.ndarray, state: np.ndarray) -> np.ndarray:
        filled, _ = fill(to_maps(prep, rho_d), _state_map(prep, state), prep.surface, cfg.window, 0.0)
        return filled.reshape(-1, 3)[prep.obs.pixels]

    res = estimate_local(prep.obs, prep.images, sensor, cfg, fill_points)
    wall["local"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    d_state = _state_map(prep, res.diffuse_state)
    s_state = _state_map(prep, res.specular_state)
    rho_d, d_new = fill(to_maps(prep, res.rho_d), d_state, prep.surface, cfg.window, 0.0)
    spec = np.concatenate([res.rho_s, res.sigma[:, None]], axis=1)
    spec_f, s_new = fill(to_maps(prep, spec), s_state, prep.surface, cfg.window,
                         np.array([0, 0, 0, cfg.sigma_default]))
    notes = np.zeros(prep.surface.size, np.uint32)
    notes[prep.obs.pixels] = res.notes
    notes = notes.reshape(prep.surface.shape)
    flags = pack_flags(d_new, s_new, notes)
    wall["fill"] = time.perf_counter() - t0
    maps = {"rho_d": rho_d, "rho_s": spec_f[..., :3], "sigma": spec_f[..., 3]}
    return maps, flags, wall


def _at_points(prep: Prepared, maps: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    px = prep.obs.pixels
    return (maps["rho_d"].reshape(-1, 3)[px], maps["rho_s"].reshape(-1, 3)[px], maps["sigma"].reshape(-1)[px])


def evaluate(prep: Prepared, maps: dict[str, np.ndarray], flags: np.ndarray, predicted: np.ndarray) -> dict:
    """Image error (Table 3) against the captures and, with truth.exr, parameter errors."""
    sensor = prep.session.rig.sensor
    finite = np.isfinite(prep.images).all(-1)
    usable = finite & (np.where(finite[..., None], prep.images, 0.0) < sensor.saturation * (1 - 1e-6)).all(-1)
    captured = np.where(np.isfinite(prep.images), prep.images, 0.0) / sensor.gain
    out = {"image_error": image_error(captured, predicted, usable)}
    truth = prep.session.read_truth()
    if truth is not None:
        t = {"rho_d": truth[0], "rho_s": truth[1], "sigma": truth[2]}
        surface = prep.surface & np.isfinite(truth[2])
        d_est = surface & (diffuse_state(flags) == ESTIMATED)
        s_est = surface & (specular_state(flags) == ESTIMATED)
        out["truth_error"] = {
            "estimated": parameter_errors(maps, t, {"rho_d": d_est, "rho_s": s_est, "sigma": s_est}),
            "all": parameter_errors(maps, t, {"rho_d": surface, "rho_s": surface, "sigma": surface}),
        }
    else:
        out["truth_error"] = None
    return out


def estimate_session(session: Session, methods: Sequence[str], cfg: EstimationConfig,
                     progress: Callable[[str], None] | None = None) -> dict[str, dict]:
    """Run the methods on a session, write results/<method>/ and return their reports."""
    say = progress or (lambda _msg: None)
    t_all = time.perf_counter()
    say("observation geometry")
    prep = prepare(session)
    reports = {}
    for method in methods:
        say(f"method {method}")
        t_m = time.perf_counter()
        if method != "local":
            raise PipelineError(f"method {method} is not available yet")
        maps, flags, wall = run_local(prep, cfg.local)
        t0 = time.perf_counter()
        predicted = render_direct(prep.obs, *_at_points(prep, maps))
        wall["rerender"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        errors = evaluate(prep, maps, flags, predicted)
        wall["errors"] = time.perf_counter() - t0
        wall_s = {**{k: round(v, 4) for k, v in prep.wall_s.items()}, **{k: round(v, 4) for k, v in wall.items()}}
        wall_s["method_total"] = round(time.perf_counter() - t_m, 4)
        wall_s["total"] = round(sum(prep.wall_s.values()) + wall_s["method_total"], 4)
        report = {
            "method": method, "variant": cfg.local.variant, "session": str(session.path),
            "size": list(prep.surface.shape), "lamps": prep.obs.lamps.tolist(),
            "wall_s": wall_s, "shadow_rays": prep.obs.shadow_rays, "skipped": prep.skipped,
            "coverage": coverage(flags), **errors,
        }
        session.write_results(method, maps, flags, report)
        session.log("estimated", method=method, wall_s=wall_s["total"])
        reports[method] = report
    say(f"done in {time.perf_counter() - t_all:.1f} s")
    return reports
