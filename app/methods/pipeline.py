"""The estimation pipeline: from a recorded session to results/<method>/ with timings and errors."""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.configs import ESTIMATION, check_config, configs_dir, load_config, read_config
from app.methods.events import Emitter, EstimationSink, Stage, emitter, silent
from app.methods.local import run_local
from app.methods.method_report import (
    Coverage,
    Floors,
    FullPathTimes,
    ImageError,
    MethodReport,
    SkippedStage,
    TruthError,
)
from app.methods.photon import forward_photon, run_photon
from app.methods.prepared import (
    MethodOutput,
    PipelineError,
    Prepared,
    at_points,
    captured_radiance,
    coverage,
    normal_confidence_map,
    prepare,
)
from app.methods.radiosity import forward_radiosity, run_radiosity
from app.methods.savings import method_seconds_on_sample
from app.session.publish import publish_results
from app.session.store import REPORT, RESULTS_DIR, Session
from estimation.core.metrics import image_error, noise_floor, parameter_errors
from estimation.core.rerender import render_direct
from estimation.core.states import ESTIMATED, diffuse_state, specular_state
from estimation.local import LocalConfig, local_config_from_dict
from estimation.photon.inverse import PhotonConfig, photon_config_from_dict
from estimation.planning.planner import planner_config_from_dict
from estimation.radiosity.solve import RadiosityConfig, radiosity_config_from_dict

METHOD_ALIASES = {"local": "local", "i": "local", "radiosity": "radiosity", "ii": "radiosity",
                  "photon": "photon", "iii": "photon"}


@dataclass(frozen=True)
class EstimationConfig:
    """All estimation knobs (configs/estimation.toml), one section per stage."""

    local: LocalConfig = field(default_factory=LocalConfig)
    radiosity: RadiosityConfig = field(default_factory=RadiosityConfig)
    photon: PhotonConfig = field(default_factory=PhotonConfig)


def load_estimation_config(path: str | Path | None = None) -> EstimationConfig:
    """Read configs/estimation.toml (or `path`) through app.configs.load_config: a file of another kind, an unknown
    table or key is an EstimationConfigError naming it; [planner] is left to its owner (load_planner_config)."""
    path = Path(path) if path is not None else configs_dir() / "estimation.toml"
    if not path.is_file() and path == configs_dir() / "estimation.toml":
        return EstimationConfig()
    return load_config(path, ESTIMATION, estimation_config_from_dict)


def estimation_config_from_dict(data: dict) -> EstimationConfig:
    """The config from parsed estimation TOML (plain dicts, as a batch job ships it to its workers); as strict as
    the file: tables of another kind or unknown ones are errors, and so are unknown keys in every table, [planner]
    included (its owner, the planner, reads it; it is checked here so that no run starts on a misspelt file)."""
    check_config(data, ESTIMATION)
    planner_config_from_dict(data)
    return EstimationConfig(local=local_config_from_dict(data.get("local", {})),
                            radiosity=radiosity_config_from_dict(data.get("radiosity", {})),
                            photon=photon_config_from_dict(data.get("photon", {})))


def estimation_config_data(path: str | Path | None = None) -> dict:
    """The parsed estimation TOML at path, its tables checked (default configs/estimation.toml; {} when that default
    is absent)."""
    path = Path(path) if path is not None else configs_dir() / "estimation.toml"
    if not path.is_file() and path == configs_dir() / "estimation.toml":
        return {}
    return read_config(path, ESTIMATION)


def with_variant(cfg: EstimationConfig, variant: str | None) -> EstimationConfig:
    """The config with the command line's --variant applied: paper (all), robust (method I), joint (method III)."""
    if variant in ("paper", "robust"):
        cfg = dataclasses.replace(cfg, local=dataclasses.replace(cfg.local, variant=variant))
    if variant in ("paper", "joint") and hasattr(cfg, "photon"):
        cfg = dataclasses.replace(cfg, photon=dataclasses.replace(cfg.photon, variant=variant))
    return cfg


def parse_methods(text: str) -> list[str]:
    """'local,radiosity' or 'I,II' -> canonical method names; unknown or unavailable ones are errors."""
    out = []
    for raw in (t.strip() for t in text.split(",")):
        if not raw:
            continue
        name = METHOD_ALIASES.get(raw.lower())
        if name is None:
            raise PipelineError(f"unknown method {raw!r}; choose from local (I), radiosity (II), photon (III)")
        if name not in METHODS:
            raise PipelineError(f"method {name} is not available yet in this version (available: "
                                f"{', '.join(METHODS)})")
        out.append(name)
    if not out:
        raise PipelineError("no method given")
    return list(dict.fromkeys(out))


# A method: fn(prepared, cfg, outputs of the methods run before it, the emitter of its part of the run) -> output.
MethodFn = Callable[[Prepared, "EstimationConfig", dict[str, MethodOutput], Emitter], MethodOutput]


def _local(prep: Prepared, cfg: EstimationConfig, done: dict[str, MethodOutput], events: Emitter) -> MethodOutput:
    return run_local(prep, cfg.local, events)


def _radiosity(prep: Prepared, cfg: EstimationConfig, done: dict[str, MethodOutput],
               events: Emitter) -> MethodOutput:
    return run_radiosity(prep, cfg.radiosity, cfg.local, done, events)


def _radiosity_forward(prep: Prepared, maps: dict[str, np.ndarray], cfg: EstimationConfig) -> np.ndarray:
    return forward_radiosity(prep, maps, cfg.radiosity)


# A method's own forward model (re-rendering captures from its parameter maps), used by `refscan report` to
# predict held-out lamps and draw difference images: fn(prepared for the lamps to predict, maps, cfg) ->
# radiance [P, N, 3]. A method without one is re-rendered with direct light (estimation/core/rerender.py).
ForwardFn = Callable[[Prepared, dict[str, np.ndarray], "EstimationConfig"], np.ndarray]
FORWARD_MODELS: dict[str, ForwardFn] = {"radiosity": _radiosity_forward}

# Every method the pipeline can run, in the order a full run takes them (later ones may start from earlier).
METHODS: dict[str, MethodFn] = {"local": _local, "radiosity": _radiosity}


def _photon(prep: Prepared, cfg: EstimationConfig, done: dict[str, MethodOutput], events: Emitter) -> MethodOutput:
    earlier = [m for m in METHODS if m != "photon"]
    return run_photon(prep, cfg.photon, cfg.local, done, events,
                      lambda name, part: METHODS[name](prep, cfg, done, part), earlier)


def _photon_forward(prep: Prepared, maps: dict[str, np.ndarray], cfg: EstimationConfig) -> np.ndarray:
    return forward_photon(prep, maps, cfg.photon)


# Method III starts from the earlier methods' output, so it is registered last.
METHODS["photon"] = _photon
FORWARD_MODELS["photon"] = _photon_forward


def predict(prep: Prepared, method: str, maps: dict[str, np.ndarray], cfg: EstimationConfig) -> np.ndarray:
    """Radiance [P, N, 3] of prep's lamps at prep's points, re-rendered from the maps by the method's own forward
    model (FORWARD_MODELS), else by direct light (eq. 1)."""
    fn = FORWARD_MODELS.get(method)
    if fn is not None:
        return np.asarray(fn(prep, maps, cfg), np.float64)
    return render_direct(prep.obs, *at_points(prep, maps))


def evaluate(prep: Prepared, maps: dict[str, np.ndarray], flags: np.ndarray, predicted: np.ndarray, *,
             method: str, cfg: EstimationConfig) -> dict:
    """Image error (Table 3) against the captures, its floors (the truth through the method's own forward model,
    the sensor noise) and, with truth.exr, parameter errors."""
    captured, usable = captured_radiance(prep)
    out = {"image_error": image_error(captured, predicted, usable),
           "floors": {"truth": None, "noise": noise_floor(captured, usable, prep.session.rig.sensor)}}
    truth = prep.session.read_truth()
    if truth is not None:
        t = {"rho_d": truth[0], "rho_s": truth[1], "sigma": truth[2]}
        out["floors"]["truth"] = image_error(captured, predict(prep, method, t, cfg), usable)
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


def _timed_method(prep: Prepared, method: str, cfg: EstimationConfig, before: Sequence[str]) -> float:
    """Seconds of one method on prep, after the methods that ran before it in the real run (untimed)."""
    done: dict[str, MethodOutput] = {}
    for name in before:
        done[name] = METHODS[name](prep, cfg, done, silent())
    t0 = time.perf_counter()
    METHODS[method](prep, cfg, done, silent())
    return time.perf_counter() - t0


def full_path_times(wall_s: dict) -> dict[str, float]:
    """What a full-path run records for later pruned runs: its method time and observation-geometry time."""
    return {"method_s": wall_s["method_total"], "observation_geometry_s": wall_s.get("observation_geometry", 0.0)}


def recorded_full_path(session: Session, method: str, lamps: list[int], size: list[int]) -> dict | None:
    """The full-path times of the method on this session recorded by an earlier run (same lamps, size), or None.

    A run with prune=False records its own (full_path_times); later pruned runs carry them on ("full_path").
    """
    file = session.path / RESULTS_DIR / method / REPORT
    try:
        rep = json.loads(file.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(rep, dict) or rep.get("lamps") != lamps or rep.get("size") != size:
        return None
    if rep.get("pruned") is False and isinstance(rep.get("wall_s"), dict):
        return full_path_times(rep["wall_s"])
    value = rep.get("full_path")
    ok = isinstance(value, dict) and all(isinstance(value.get(k), (int, float))
                                         for k in ("method_s", "observation_geometry_s"))
    return value if ok else None


def skip_savings(prep: Prepared, method: str, cfg: EstimationConfig, own: list[dict], method_s: float,
                 estimate: bool, before: Sequence[str] = (), measured: dict | None = None) -> list[dict]:
    """The skipped stages of one method's report, each with the time it saved (estimated where not given).

    before: the methods that ran before this one in the same run (a method may start from their outputs);
    measured: this method's full-path times on this session from an earlier run (then nothing is sampled).
    """
    out = []
    n_kept = max(1, len(prep.obs.lamps))
    for entry in prep.skipped:
        entry = dict(entry)
        if entry["stage"] == "shadow rays" and prep.prune and measured is not None:
            full = measured["observation_geometry_s"]
            entry["saved_s"] = round(max(0.0, full - prep.wall_s["observation_geometry"]), 4)
            entry["saved_how"] = (f"measured: the observation geometry with shadow rays took {full:.3f} s on this "
                                  "session in an earlier full-path run, minus this run's")
        if entry["stage"].startswith("lamps "):
            entry["saved_s"] = round(entry["saved_s"] + method_s * len(prep.dropped_lamps) / n_kept, 4)
            entry["saved_how"] = ("their share of the observation geometry and of this method's time, both "
                                  "measured per lamp on the kept captures")
        out.append(entry)
    for entry in own:
        entry = dict(entry)
        if "saved_s" not in entry and prep.prune and measured is not None:
            full = measured["method_s"]
            entry["saved_s"] = round(max(0.0, full - method_s), 4)
            entry["saved_how"] = (f"measured: this method's full path (nothing left out) took {full:.3f} s on "
                                  "this session in an earlier run, minus this run's method time")
        elif "saved_s" not in entry and estimate and prep.prune:
            try:
                full, how = method_seconds_on_sample(prep.session, prep.obs.lamps.tolist(),
                                                     lambda p: _timed_method(p, method, cfg, before),
                                                     lambda s: prepare(s, prune=False))
                entry["saved_s"] = round(max(0.0, full - method_s), 4)
                entry["saved_how"] = f"{how}, minus this run's method time"
            except (ValueError, OSError, ArithmeticError) as e:
                entry["saved_s"] = None
                entry["saved_how"] = f"not estimated: the timed sample failed ({str(e).splitlines()[0][:120]})"
        out.append(entry)
    return out


def estimate_session(session: Session, methods: Sequence[str], cfg: EstimationConfig, *,
                     events: EstimationSink | None = None, cancel: threading.Event | None = None,
                     prune: bool = True, savings: bool = True) -> dict[str, MethodReport]:
    """Run the methods on a session, write results/<method>/ and return their reports.

    events receives an EstimationEvent per stage (and per iteration of an iterative method), in order, the last
    one DONE (app/methods/events.py). Setting cancel stops the run at its next event or between stages with
    EstimationCancelled; the method it was in writes no results (those finished before it keep theirs).
    prune leaves out what the scene does not need (app/methods/prepared.py, app/methods/local.py, the methods' own
    skips); prune=False runs the full path. With savings, a skip a method reports without its time saved is
    timed on a pixel subsample of the session's full path (app/methods/savings.py).
    """
    for method in methods:
        session.results_dir(method)                  # a symlinked or escaping results folder: refused before any work
    em = emitter(events, cancel)
    parts = 1 + len(methods)                         # the observation geometry, then each method: equal parts
    t_all = time.perf_counter()
    em.part(0.0, 1 / parts).emit(Stage.GEOMETRY, "observation geometry")
    prep = prepare(session, prune=prune)
    reports: dict[str, MethodReport] = {}
    done: dict[str, MethodOutput] = {}
    for i, method in enumerate(methods):
        if method not in METHODS:
            raise PipelineError(f"method {method} is not available yet")
        part = em.part((i + 1) / parts, (i + 2) / parts, method)
        part.emit(Stage.METHOD, f"method {method}")
        t_m = time.perf_counter()
        out = METHODS[method](prep, cfg, done, part)
        em.check()
        done[method] = out
        t0 = time.perf_counter()
        errors = evaluate(prep, out.maps, out.flags, out.predicted, method=method, cfg=cfg)
        wall = {**prep.wall_s, **out.wall_s, "errors": time.perf_counter() - t0}
        wall_s = {k: round(v, 4) for k, v in wall.items()}
        wall_s["method_total"] = round(time.perf_counter() - t_m, 4)
        wall_s["total"] = round(sum(prep.wall_s.values()) + wall_s["method_total"], 4)
        lamps, size = prep.obs.lamps.tolist(), list(prep.surface.shape)
        measured = full_path_times(wall_s) if not prune else recorded_full_path(session, method, lamps, size)
        skipped = skip_savings(prep, method, cfg, out.report.pop("skipped", []), wall_s["method_total"], savings,
                               [m for m in done if m != method], measured)
        report = MethodReport(
            method=method, session=str(session.path), size=(size[0], size[1]), lamps=tuple(lamps), wall_s=wall_s,
            shadow_rays=prep.obs.shadow_rays, pruned=prune,
            full_path=None if measured is None else FullPathTimes.from_json(measured),
            dropped_lamps=tuple(prep.dropped_lamps), skipped=tuple(SkippedStage.from_json(e) for e in skipped),
            coverage=Coverage.from_json(coverage(out.flags)),
            diffuse_coverage=Coverage.from_json(coverage(out.flags, diffuse_state)),
            specular_coverage=Coverage.from_json(coverage(out.flags, specular_state)), extra=out.report,
            image_error=ImageError.from_json(errors["image_error"]),
            truth_error=None if errors["truth_error"] is None else TruthError.from_json(errors["truth_error"]),
            floors=Floors.from_json(errors["floors"]),
        )
        em.check()
        maps = {**out.maps, "normal_confidence": normal_confidence_map(prep)}   # docs/session-format.md
        publish_results(session, method, maps, out.flags, report.to_json())
        session.log("estimated", method=method, wall_s=wall_s["total"])
        reports[method] = report
    em.done(f"done in {time.perf_counter() - t_all:.1f} s")
    return reports
