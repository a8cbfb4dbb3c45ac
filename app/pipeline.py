"""The estimation pipeline: from a recorded session to results/<method>/ with timings and errors."""

from __future__ import annotations

import dataclasses
import time
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.config import configs_dir
from app.method_local import run_local
from app.prepared import MethodOutput, PipelineError, Prepared, coverage, prepare
from app.session import Session
from estimation.local import LocalConfig, local_config_from_dict
from estimation.metrics import image_error, parameter_errors
from estimation.states import ESTIMATED, diffuse_state, specular_state

METHOD_ALIASES = {"local": "local", "i": "local", "radiosity": "radiosity", "ii": "radiosity",
                  "photon": "photon", "iii": "photon"}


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


MethodFn = Callable[[Prepared, "EstimationConfig", dict[str, MethodOutput], Callable[[str], None]], MethodOutput]


def _local(prep: Prepared, cfg: EstimationConfig, done: dict[str, MethodOutput],
           say: Callable[[str], None]) -> MethodOutput:
    return run_local(prep, cfg.local, say)


# Every method the pipeline can run, in the order a full run takes them (later ones may start from earlier).
METHODS: dict[str, MethodFn] = {"local": _local}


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
    reports: dict[str, dict] = {}
    done: dict[str, MethodOutput] = {}
    for method in methods:
        if method not in METHODS:
            raise PipelineError(f"method {method} is not available yet")
        say(f"method {method}")
        t_m = time.perf_counter()
        out = METHODS[method](prep, cfg, done, say)
        done[method] = out
        t0 = time.perf_counter()
        errors = evaluate(prep, out.maps, out.flags, out.predicted)
        wall = {**prep.wall_s, **out.wall_s, "errors": time.perf_counter() - t0}
        wall_s = {k: round(v, 4) for k, v in wall.items()}
        wall_s["method_total"] = round(time.perf_counter() - t_m, 4)
        wall_s["total"] = round(sum(prep.wall_s.values()) + wall_s["method_total"], 4)
        report = {
            "method": method, "session": str(session.path), "size": list(prep.surface.shape),
            "lamps": prep.obs.lamps.tolist(), "wall_s": wall_s, "shadow_rays": prep.obs.shadow_rays,
            "skipped": prep.skipped + out.report.pop("skipped", []), "coverage": coverage(out.flags),
            **out.report, **errors,
        }
        session.write_results(method, out.maps, out.flags, report)
        session.log("estimated", method=method, wall_s=wall_s["total"])
        reports[method] = report
    say(f"done in {time.perf_counter() - t_all:.1f} s")
    return reports
