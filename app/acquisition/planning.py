"""`refscan plan`: choose the lamps of a session or a built-in scene from its range scan (paper 2.3).

The computation is estimation/planning/planner.py (and uncertainty.py); this module reads the configuration, gets the
range image (a session's range.exr, or a simulated scan of a scene), assembles the report (Table 1 row,
Fig. 8 curves), records the plan in the session and draws the plots.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from app.configs import ESTIMATION, configs_dir, load_config, rig_for
from app.session.store import Session
from estimation.core.observe import Observations, observation_geometry
from estimation.core.rig import RigConfig
from estimation.core.surface import range_to_mesh, valid_range
from estimation.planning.classify import model_classes
from estimation.planning.planner import (
    PlannerConfig,
    Selection,
    coverage_of,
    extend_selection,
    format_table1_row,
    greedy_select,
    no_diffuse_facing,
    planner_config_from_dict,
    selection_of,
    table1_row,
)
from estimation.planning.uncertainty import PARAMS, greedy_uncertainty, observation_factors, predicted_sd, sd_image
from sim.render import Renderer
from sim.scenes import get_scene

ESTIMATION_CONFIG = "estimation.toml"


@dataclass(frozen=True)
class PlanOutcome:
    """A plan: the JSON-able report plus the curves and maps the plots need."""

    report: dict
    selection: Selection           # coverage along the adopted pick order
    extended: Selection            # the paper rule continued past its stop (dashed in Fig. 8)
    scores: np.ndarray | None      # uncertainty planner: normalised score after 0..m picks
    sd_map: np.ndarray | None      # [n_rows, n_cols, 3] predicted sd of (rho_d, rho_s, sigma), NaN off-surface
    classes: np.ndarray | None = None     # [P, N] the pixel classes planned with (rows = candidates)
    candidates: np.ndarray | None = None  # [P] lamp index of each row of classes


# ---------------------------------------------------------------- configuration and sources


def load_planner_config(path: str | Path | None = None) -> PlannerConfig:
    """[planner] of an estimation TOML (default configs/estimation.toml; the built-in defaults if absent), read
    through app.configs.load_config: another kind of file, an unknown table or key is an EstimationConfigError."""
    file = Path(path) if path is not None else configs_dir() / ESTIMATION_CONFIG
    if path is None and not file.is_file():
        return PlannerConfig()
    return load_config(file, ESTIMATION, planner_config_from_dict)


def with_choices(cfg: PlannerConfig, planner: str | None, classify: str | None) -> PlannerConfig:
    """The config with the command line's --planner / --classify applied."""
    return dataclasses.replace(cfg, method=planner or cfg.method, classify=classify or cfg.classify)


def scene_range(name: str, rig: RigConfig) -> np.ndarray:
    """The simulated range scan of a built-in scene [n_rows, n_cols] (NaN where the ray misses)."""
    return Renderer(get_scene(name), rig).range_image()


# ---------------------------------------------------------------- planning


def _rounded(x: float) -> float:
    """A fraction rounded for the report."""
    return round(float(x), 6)


def _row(sel: Selection) -> dict:
    """Table 1 row with rounded fractions."""
    return {k: (_rounded(v) if isinstance(v, float) else v) for k, v in table1_row(sel).items()}


def _sd_summary(sd: np.ndarray) -> dict:
    """Median and 90th percentile of the predicted sds per parameter."""
    return {p: {"median": _rounded(np.median(sd[:, k])), "p90": _rounded(np.percentile(sd[:, k], 90))}
            for k, p in enumerate(PARAMS)} if len(sd) else {}


def _geometry_report(obs: Observations, rig: RigConfig, n_points: int) -> dict:
    """Size, points and what the shadow test did."""
    return {"size": [rig.n_rows, rig.n_cols], "surface_pixels": n_points, "observed_points": len(obs.pixels),
            "candidate_lamps": len(obs.lamps), "shadows_skipped": obs.shadows_skipped,
            "shadow_rays": obs.shadow_rays, "shadowed_observations": int(obs.shadowed.sum())}


def _selection_report(adopted: Selection, rule: Selection, lamps: np.ndarray, cfg: PlannerConfig) -> dict:
    """The adopted lamps, their Table 1 row, the threshold and the per-pick curves."""
    n = max(adopted.n_points, 1)
    return {
        "planner": cfg.method, "classify": cfg.classify, "selected": lamps.tolist(), **_row(adopted),
        "table1": format_table1_row(table1_row(adopted)),
        "threshold": {"stop_fraction": cfg.stop_fraction, "specular_all60_points": rule.specular_all,
                      "th_points": rule.threshold, "diffuse_min_gain": cfg.diffuse_min_gain},
        "curve": {"kinds": list(adopted.kinds), "gains": adopted.gains.tolist(),
                  "diffuse": [_rounded(v / n) for v in adopted.diffuse],
                  "specular": [_rounded(v / n) for v in adopted.specular]},
    }


def _classes_report(classes: dict[str, np.ndarray], rows: np.ndarray, obs: Observations, cfg: PlannerConfig,
                    n_points: int) -> dict:
    """Coverage of the adopted lamps under both classifications; facing points without a diffuse-only one."""
    return {
        "coverage_by_classification": {name: {k: _rounded(v) for k, v in coverage_of(c, rows, cfg, n_points).items()}
                                       for name, c in classes.items()},
        "no_diffuse_facing": no_diffuse_facing(classes["paper"], obs.cos_v, cfg.facing_deg),
        "no_diffuse_facing_model": no_diffuse_facing(classes["model"], obs.cos_v, cfg.facing_deg),
        "model_bounds": dataclasses.asdict(cfg.model),
    }


def plan_range(range_image: np.ndarray, rig: RigConfig, cfg: PlannerConfig, shadows: bool | None = None,
               want_sd: bool = False) -> PlanOutcome:
    """Plan from a range image: observation geometry, classes, the configured planner, the report."""
    t = {"start": time.perf_counter()}
    mesh = range_to_mesh(range_image, rig)
    t["mesh"] = time.perf_counter()
    obs = observation_geometry(mesh, rig, shadows=shadows)
    t["observe"] = time.perf_counter()
    n_points = int(valid_range(range_image, rig).sum())
    classes = {"paper": obs.cls, "model": model_classes(obs, rig, cfg.model)}
    cls = classes[cfg.classify]
    rule = greedy_select(cls, cfg, n_points)
    t["select"] = time.perf_counter()
    need_factors = want_sd or cfg.method == "uncertainty"
    factors = observation_factors(obs, rig.sensor, cfg.uncertainty) if need_factors else None
    unc = greedy_uncertainty(factors, obs.lamps, cfg.uncertainty) if cfg.method == "uncertainty" else None
    rows = unc.rows if unc is not None else rule.rows
    adopted = selection_of(cls, rows, cfg, n_points) if unc is not None else rule
    sd = predicted_sd(factors, rows, cfg.uncertainty) if factors is not None else None
    t["uncertainty"] = time.perf_counter()
    report = {**_selection_report(adopted, rule, obs.lamps[rows], cfg), **_geometry_report(obs, rig, n_points),
              **_classes_report(classes, rows, obs, cfg, n_points)}
    if unc is not None:
        report["uncertainty"] = {
            "prior": dataclasses.asdict(cfg.uncertainty), "scores": [_rounded(s / unc.scores[0]) for s in unc.scores],
            "paper_rule": {"selected": obs.lamps[rule.rows].tolist(), **_row(rule)},
        }
    if sd is not None:
        report["predicted_sd"] = _sd_summary(sd)
    report["timings"] = {k: round(t[k] - t[prev], 3) for prev, k in zip(t, list(t)[1:], strict=False)}
    report["seconds"] = round(t["uncertainty"] - t["start"], 3)
    scores = None if unc is None else unc.scores / unc.scores[0]
    sd_map = None if sd is None else sd_image(obs.pixels, sd, (rig.n_rows, rig.n_cols))
    return PlanOutcome(report=report, selection=adopted, extended=extend_selection(cls, rule, cfg),
                       scores=scores, sd_map=sd_map, classes=cls, candidates=obs.lamps)


def replan(outcome: PlanOutcome, lamps: list[int], cfg: PlannerConfig) -> PlanOutcome:
    """The outcome for an operator's own lamp list (in its order): coverage recomputed from the planned classes."""
    if outcome.classes is None or outcome.candidates is None:
        raise ValueError("plan: this plan keeps no pixel classes, so its lamps cannot be edited")
    row_of = {int(p): k for k, p in enumerate(outcome.candidates)}
    unknown = [p for p in lamps if p not in row_of]
    if unknown:
        raise ValueError(f"plan: lamps {unknown} are not among the candidate lamps")
    rows = np.asarray([row_of[p] for p in lamps], np.int64)
    n = outcome.selection.n_points
    sel = selection_of(outcome.classes, rows, cfg, n)
    report = {**outcome.report, **_selection_report(sel, outcome.selection, np.asarray(lamps, np.int64), cfg),
              "edited": True}
    report["threshold"] = outcome.report.get("threshold", report["threshold"])
    report["coverage_by_classification"] = {cfg.classify: {k: _rounded(v) for k, v in
                                                           coverage_of(outcome.classes, rows, cfg, n).items()}}
    return dataclasses.replace(outcome, report=report, selection=sel,
                               extended=selection_of(outcome.classes, rows[:0], cfg, n), scores=None)


def plan_source(session: str | None, scene: str | None, *, config: str | None = None, rig: str | None = None,
                rows: int | None = None, cols: int | None = None, planner: str | None = None,
                classify: str | None = None, shadows: bool | None = None, want_sd: bool = False) -> PlanOutcome:
    """Plan a session directory (recording the plan in it) or a built-in scene (simulating its range scan)."""
    if (session is None) == (scene is None):
        raise ValueError("plan: give either a session directory or --scene NAME, not both or neither")
    cfg = with_choices(load_planner_config(config), planner, classify)
    if scene is not None:
        the_rig = rig_for(rig, rows, cols)
        t0 = time.perf_counter()
        r = scene_range(scene, the_rig)
        scan_s = time.perf_counter() - t0
        outcome = plan_range(r, the_rig, cfg, shadows, want_sd)
        outcome.report.update(source={"scene": scene}, range_scan_seconds=round(scan_s, 3))
        return outcome
    if rig is not None or rows is not None or cols is not None:
        raise ValueError("plan: --rig/--rows/--cols apply to --scene only (a session has its own rig)")
    return plan_session(session, cfg, shadows, want_sd)


def plan_session(path: str | Path, cfg: PlannerConfig, shadows: bool | None = None,
                 want_sd: bool = False) -> PlanOutcome:
    """Plan a recorded session from its range.exr; write the lamps into session.toml and log the plan."""
    session = Session.open(path)
    outcome = plan_range(session.read_range().astype(np.float64), session.rig, cfg, shadows, want_sd)
    outcome.report["source"] = {"session": str(session.path)}
    session.set_plan(outcome.report["selected"])
    session.log("plan", **log_fields(outcome.report))
    return outcome


def log_fields(report: dict) -> dict:
    """The plan's summary for log.jsonl (no per-pick curves)."""
    keys = ("planner", "classify", "selected", "n_selected", "lamps_for_full_diffuse", "diffuse_coverage",
            "diffuse_coverage_all60", "specular_coverage", "specular_coverage_all60", "shadows_skipped",
            "shadow_rays", "seconds")
    return {k: report[k] for k in keys if k in report}


# ---------------------------------------------------------------- text and plots


def format_report(report: dict) -> str:
    """Human-readable lines: the lamps, the Table 1 row and what was skipped or cannot be covered."""
    f, fm = report["no_diffuse_facing"], report["no_diffuse_facing_model"]
    shadows = ("skipped (convex surface: no concave vertex)" if report["shadows_skipped"]
               else f"{report['shadow_rays']:,} rays, {report['shadowed_observations']:,} observations shadowed")
    lines = [
        f"planner {report['planner']}, classification {report['classify']}: "
        f"{report['n_selected']} lamps {','.join(map(str, report['selected'])) or '-'}",
        "Table 1 row: lamps(for full diffuse)  diffuse  specular  specular with all 60",
        f"             {report['table1']}",
        f"diffuse reachable with all 60: {100 * report['diffuse_coverage_all60']:.1f}% of "
        f"{report['surface_pixels']:,} surface pixels",
        f"shadow rays: {shadows}",
        f"facing the camera (theta_v <= {f['facing_deg']:g} deg) with no diffuse-only observation at the paper's "
        f"theta_th1: {f['points']:,} of {f['facing_points']:,} ({100 * f['fraction']:.1f}%); with model classes: "
        f"{fm['points']:,} ({100 * fm['fraction']:.1f}%)",
    ]
    for name, c in report["coverage_by_classification"].items():
        lines.append(f"coverage by {name} classes: diffuse {100 * c['diffuse_coverage']:.1f}% "
                     f"(all 60: {100 * c['diffuse_coverage_all60']:.1f}%), "
                     f"specular {100 * c['specular_coverage']:.2f}% "
                     f"(all 60: {100 * c['specular_coverage_all60']:.2f}%)")
    if "uncertainty" in report:
        u = report["uncertainty"]
        lines.append(f"uncertainty score (sum of sd / prior sd, relative): {u['scores'][-1]:.4f}; the paper rule "
                     f"would pick {len(u['paper_rule']['selected'])} lamps")
    for p, s in report.get("predicted_sd", {}).items():
        lines.append(f"predicted sd of {p}: median {s['median']:.4g}, 90th percentile {s['p90']:.4g}")
    lines.append(f"planned in {report['seconds']:.2f} s")
    return "\n".join(lines)


def png_path(path: str | Path) -> Path:
    """A .png output path, or ValueError."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"plot file {path} must end in .png")
    return path


def plot_coverage(outcome: PlanOutcome, path: str | Path) -> Path:
    """Fig. 8: estimable points (% of surface pixels) against the number of selected lamps, PNG."""
    path = png_path(path)
    fig = Figure(figsize=(13 if outcome.scores is not None else 9, 4))
    draw_coverage(fig, outcome)
    fig.savefig(path, dpi=110)
    return path


def draw_coverage(fig, outcome: PlanOutcome) -> None:
    """Draw Fig. 8's coverage curves (and the uncertainty score, if any) into a matplotlib Figure."""
    sel, ext, rep = outcome.selection, outcome.extended, outcome.report
    n = max(sel.n_points, 1)
    panels = [("(a) diffuse reflectance rho_d", sel.diffuse, sel.diffuse_all),
              ("(b) specular reflectance rho_s and roughness sigma", sel.specular, sel.specular_all)]
    axes = fig.subplots(1, 3 if outcome.scores is not None else 2, squeeze=False)
    rule_ext = {"(a)": ext.diffuse, "(b)": ext.specular}
    m0 = len(sel.rows)
    for ax, (title, curve, best) in zip(axes[0], panels, strict=False):
        k = np.arange(len(curve))
        ax.plot(k, 100 * curve / n, "o-", label=f"{rep['planner']} planner ({rep['classify']} classes)")
        if rep["planner"] == "paper" and len(ext.rows):
            tail = rule_ext[title[:3]]
            ax.plot(np.arange(m0, m0 + len(tail)), 100 * tail / n, ":", color="grey",
                    label="rule continued past th")
        ax.axhline(100 * best / n, color="k", lw=0.8, ls="--", label="all 60 lamps")
        ax.set_xlabel("number of selected lamps")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_ylabel("estimable points (% of surface pixels)")
        ax.set_title(title, fontsize=10)
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    if outcome.scores is not None:
        ax = axes[0][2]
        ax.plot(np.arange(len(outcome.scores)), outcome.scores, "o-")
        ax.set_xlabel("number of selected lamps")
        ax.set_ylabel("sum of predicted sd / prior sd (relative to no lamp)")
        ax.set_title("(c) predicted uncertainty", fontsize=10)
        ax.grid(alpha=0.3)
    fig.suptitle(f"{_source_name(rep)}: {rep['table1']} (lamps(full diffuse), diffuse, specular, specular all 60)",
                 fontsize=10)
    fig.tight_layout()


def plot_sd_map(outcome: PlanOutcome, path: str | Path) -> Path:
    """The operator's map of the predicted standard deviation of rho_d, rho_s and sigma per pixel, PNG."""
    path = png_path(path)
    if outcome.sd_map is None:
        raise ValueError("plot: no predicted standard deviation was computed")
    fig = Figure(figsize=(13, 4.2))
    axes = fig.subplots(1, 3)
    units = {"rho_d": "", "rho_s": "", "sigma": " (rad)"}
    for k, (ax, p) in enumerate(zip(axes, PARAMS, strict=True)):
        sd = outcome.sd_map[..., k]
        finite = sd[np.isfinite(sd) & (sd > 0)]
        top = float(finite.max()) if len(finite) else 1.0
        norm = LogNorm(vmin=max(float(finite.min()) if len(finite) else top, top * 1e-3), vmax=top)
        im = ax.imshow(sd, origin="lower", cmap="viridis", aspect="auto", norm=norm)
        ax.set_title(f"predicted sd of {p}{units[p]}", fontsize=10)
        ax.set_xlabel("column j (scan angle)")
        ax.set_ylabel("row i (height, bottom = z_min)")
        fig.colorbar(im, ax=ax, label=f"sd{units[p]} (log scale)")
    fig.suptitle(f"{_source_name(outcome.report)}: {outcome.report['n_selected']} lamps "
                 f"({outcome.report['planner']} planner)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def _source_name(report: dict) -> str:
    """'scene sphere' or 'session PATH' for plot titles."""
    src = report.get("source", {})
    return next((f"{k} {v}" for k, v in src.items()), "plan")
