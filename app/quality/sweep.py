"""`refscan bench --sweep`: every method's quality knob swept, error against run time (a Pareto view)."""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path

from app.methods.method_report import MethodReport
from app.methods.pipeline import METHODS, EstimationConfig, estimate_session, load_estimation_config
from app.quality.bench import simulated_bench_session
from app.quality.figures import pareto_figure, save_figure
from app.session.store import Session
from estimation.core.rig import RigConfig
from sim.scenes import SCENE_NAMES

# method -> (config section, knob, settings from cheap to expensive); method I's knob acts in its robust fit
SWEEPS: dict[str, tuple[str, str, tuple]] = {
    "local": ("local", "sigma_grid", (6, 12, 24)),
    "radiosity": ("radiosity", "rays_per_patch", (8, 32, 128)),
    "photon": ("photon", "photons", (25_000, 100_000, 400_000)),
}


SWEEP_BASE: dict[str, dict] = {"local": {"variant": "robust"}}


def with_knob(cfg: EstimationConfig, section: str, knob: str, value: object) -> EstimationConfig:
    """The config with one knob of one section replaced (plus the section's sweep base settings)."""
    changes = {**SWEEP_BASE.get(section, {}), knob: value}
    return dataclasses.replace(cfg, **{section: dataclasses.replace(getattr(cfg, section), **changes)})


def _point(report: MethodReport) -> dict:
    """The figures of one run: wall seconds of the method and its errors."""
    return {"method_s": report.wall_s["method_total"], "relative_rmse": report.image_error.relative_rmse,
            "image_mean": report.image_error.mean, "rho_d_err": report.truth_rel("rho_d")}


def sweep_session(session: Session, cfg: EstimationConfig, methods: tuple[str, ...]) -> dict:
    """Run each method at each setting of its knob (results are rewritten each run); return the points."""
    out: dict = {}
    for m in methods:
        section, knob, values = SWEEPS[m]
        pts = []
        for v in values:
            rep = estimate_session(session, [m], with_knob(cfg, section, knob, v), savings=False)[m]
            pts.append({knob: v, **_point(rep)})
        out[m] = {"knob": f"{section}.{knob}", "points": pts}
    return out


def run_sweep(source: str, rig: RigConfig, size: int = 128, n_lamps: int = 12, plot: str | None = None) -> dict:
    """Sweep on a recorded session (copied, so nothing recorded is touched) or on a simulated scene."""
    methods = tuple(m for m in METHODS if m in SWEEPS)
    cfg = load_estimation_config()
    with tempfile.TemporaryDirectory(prefix="refscan-sweep-") as tmp:
        if source in SCENE_NAMES:
            session = simulated_bench_session(Path(tmp) / "s", rig.with_size(size, size), source, n_lamps, 16, 3)
        else:
            src = Session.open(source)
            session = _copy_session(src, Path(tmp) / "s")
        result = {"source": source, "size": [session.rig.n_rows, session.rig.n_cols],
                  "lamps": [p for p in session.captured_lamps() if p not in session.held_out],
                  "methods": sweep_session(session, cfg, methods)}
    if plot:
        # parameter error against truth where the session has it (simulated), else the image error
        key = "rho_d_err" if all(p["rho_d_err"] is not None for r in result["methods"].values()
                                 for p in r["points"]) else "relative_rmse"
        label = "rho_d mean relative error (estimated pixels)" if key == "rho_d_err" else "image relative RMSE"
        curves = {m: [(p["method_s"], p[key]) for p in r["points"]] for m, r in result["methods"].items()}
        save_figure(pareto_figure(curves, label, f"error against run time: {source}"), Path(plot))
        result["plot"] = plot
    return result


def _copy_session(src: Session, dst: Path) -> Session:
    """A working copy of a recorded session's inputs (range, captures, truth) for sweeping."""
    s = Session.create(dst, src.rig, src.object_name, scene=src.scene, seed=src.seed)
    s.write_range(src.read_range())
    truth = src.read_truth()
    if truth is not None:
        s.write_truth(*truth)
    for p in src.captured_lamps():
        s.write_capture(p, src.read_capture(p))
    s.set_plan(src.plan)
    if src.held_out:
        s.set_held_out(src.held_out)
    return s


def format_sweep(result: dict) -> str:
    """One line per setting: wall time and errors."""
    lines = [f"sweep on {result['source']} ({'x'.join(map(str, result['size']))}, {len(result['lamps'])} captures)"]
    for m, r in result["methods"].items():
        for p in r["points"]:
            knob = r["knob"].split(".")[1]
            err = "-" if p["rho_d_err"] is None else f"{100 * p['rho_d_err']:.2f}%"
            lines.append(f"  {m:<10} {r['knob']} = {p[knob]:<8} {p['method_s']:8.2f} s  image rel RMSE "
                         f"{100 * p['relative_rmse']:6.2f}%  image mean {p['image_mean']:7.2f}  rho_d err {err}")
    if result.get("plot"):
        lines.append(f"plot: {result['plot']}")
    return "\n".join(lines)
