"""`refscan report`: report.md and the figures it embeds (app/quality/figures.py), for a session's results.

Everything is read from the session (results/<method>/params.exr + report.json, captures, range, truth.exr)
and written only under the report directory (default SESSION/report/): report.md, summary.json and fig_*.png,
each atomically. Recorded data are never touched. How each figure is normalised is stated under it.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from app.methods.events import EstimationSink, Stage, emitter
from app.methods.forward import forward_name, prepared_for
from app.methods.method_report import PARAMETERS, ImageError, MethodReport
from app.methods.pipeline import EstimationConfig, load_estimation_config, predict
from app.methods.prepared import PipelineError, captured_radiance
from app.methods.relight import ViewSpec, relight_surface, render_relit, view_scene
from app.quality.figures import (
    difference_figure,
    iteration_figure,
    iteration_series,
    param_figure,
    pareto_figure,
    relit_figure,
    save_figure,
    wall_figure,
)
from app.quality.mitsuba_rerender import RerenderSettings, mitsuba_heldout, require_mitsuba
from app.session import atomic
from app.session.store import CAPTURES_DIR, MANIFEST, REPORT, RESULTS_DIR, Session
from estimation.core.metrics import heldout_errors, scale_255
from estimation.core.states import (
    ESTIMATED,
    NO_SURFACE,
    NOTE_NAMES,
    diffuse_state,
    overall_state,
    specular_state,
)

REPORT_DIR = "report"
RELIGHT_VIEW_DEG = 0.0                                   # the front view looks at the object from +x
RELIGHT_AZIMUTHS_DEG = (-90, -45, 0, 45, 90)              # lights at lamp radius, relative to the view
RELIGHT_SIZE = 128
# The Mitsuba held-out table's row of truth.exr's parameters (simulated sessions): what the mesh alone costs.
TRUTH_ROW = "truth.exr"


@dataclass(frozen=True)
class MethodResult:
    """One method's recorded result."""

    name: str
    params: dict[str, np.ndarray]
    flags: np.ndarray
    report: MethodReport


@dataclass(frozen=True)
class ReportOutcome:
    """What `write_report` wrote."""

    path: Path               # report.md
    figures: tuple[Path, ...]
    summary: dict


# ---------------------------------------------------------------- inputs


def report_dir(session: Session, out: str | Path | None) -> Path:
    """The report directory: SESSION/report by default; never the session itself, its results or captures."""
    root = session.path.resolve()
    folder = (Path(out) if out is not None else session.path / REPORT_DIR).resolve()
    bad = folder == root or any(folder == root / d or root / d in folder.parents for d in (RESULTS_DIR, CAPTURES_DIR))
    if bad or (folder / MANIFEST).exists():
        raise PipelineError(f"report: {folder} holds recorded data; choose a directory of its own (default "
                            f"{session.path / REPORT_DIR})")
    return folder


def load_results(session: Session) -> list[MethodResult]:
    """Every method with complete results, in the pipeline's order (local, radiosity, photon, then others)."""
    order = {"local": 0, "radiosity": 1, "photon": 2}
    names = sorted(session.results_methods(), key=lambda m: (order.get(m, 9), m))
    out = []
    for m in names:
        r = session.read_results(m)
        report = MethodReport.from_json(r.report, source=str(session.path / RESULTS_DIR / m / REPORT))
        out.append(MethodResult(m, r.params, r.flags, report))
    return out


# ---------------------------------------------------------------- numbers


def heldout(session: Session, results: list[MethodResult], cfg: EstimationConfig) -> dict[str, dict]:
    """Errors of each method's prediction of the held-out lamps' captures (empty without held-out captures)."""
    lamps = [p for p in session.held_out if p in session.captured_lamps()]
    if not lamps or not results:
        return {}
    prep = prepared_for(session, lamps)
    captured, usable = captured_radiance(prep)
    usable = usable & np.isfinite(captured).all(-1)
    out = {}
    for r in results:
        pred = predict(prep, r.name, r.params, cfg)
        out[r.name] = {"lamps": prep.obs.lamps.tolist(), "forward": forward_name(r.name),
                       **heldout_errors(captured, np.nan_to_num(pred), usable)}
    return out


def difference_images(session: Session, results: list[MethodResult], lamp: int, cfg: EstimationConfig
                      ) -> tuple[dict[str, np.ndarray], float]:
    """|captured - re-rendered| summed over RGB per method [R, C] on Table 3's 0-255 scale, and that scale.

    255 is the 99.9th percentile of the lamp's usable captured radiance (estimation.core.metrics.scale_255);
    NaN off the surface and where the capture is NaN, inf or clipped.
    """
    prep = prepared_for(session, [lamp])
    captured, usable = captured_radiance(prep)
    c = captured[0][usable[0]]
    top, scale = scale_255(c) if c.size else (0.0, 0.0)
    shape = prep.surface.shape
    out = {}
    for r in results:
        pred = np.nan_to_num(predict(prep, r.name, r.params, cfg)[0])
        d = np.where(usable[0], np.abs(captured[0] - pred).sum(axis=1) * scale, np.nan)
        img = np.full(shape[0] * shape[1], np.nan)
        img[prep.obs.pixels] = d
        out[r.name] = img.reshape(shape)
    return out, top


def relight_lights(session: Session) -> list[tuple[str, np.ndarray]]:
    """The virtual lights of Fig. 25: five around the object at the lamps' radius and one above it."""
    rig = session.rig
    z = rig.z_c + 0.05
    out = []
    for a in RELIGHT_AZIMUTHS_DEG:
        phi = math.radians(RELIGHT_VIEW_DEG + a)
        out.append((f"light at {a:+d} deg", np.array([rig.r_lamp * math.cos(phi), rig.r_lamp * math.sin(phi), z])))
    out.append(("light above", np.array([0.05, 0.0, rig.z_max + 0.15])))
    return out


def relit_images(session: Session, params: dict[str, np.ndarray]) -> list[np.ndarray]:
    """Radiance [S, S, 3] of an orthographic front view under each of relight_lights (direct light, shadows)."""
    surface = relight_surface(session.read_range(), session.rig, params)
    scene = view_scene(surface, ViewSpec("front", RELIGHT_VIEW_DEG, RELIGHT_SIZE))
    return [render_relit(scene, light, shadows=True) for _, light in relight_lights(session)]


# ---------------------------------------------------------------- markdown


def _fmt(x: object, digits: int = 3, pct: bool = False) -> str:
    """A number for a table cell ('-' when missing)."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "inf" if isinstance(x, float) and x == math.inf else "-"
    return f"{100 * float(x):.2f} %" if pct else f"{float(x):.{digits}f}"


def _table(head: list[str], rows: list[list[str]]) -> str:
    """A markdown table."""
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def estimated_shares(flags: np.ndarray) -> tuple[float | None, float | None]:
    """Share of surface pixels whose diffuse, and whose specular, state is ESTIMATED."""
    surface = overall_state(flags) != NO_SURFACE
    n = int(surface.sum())
    if n == 0:
        return None, None
    return (float((surface & (diffuse_state(flags) == ESTIMATED)).sum() / n),
            float((surface & (specular_state(flags) == ESTIMATED)).sum() / n))


def truth_rows(results: list[MethodResult], which: str) -> list[list[str]]:
    """Parameter-error table rows (mean relative / RMSE / n) over the 'estimated' or 'all' pixels."""
    rows = []
    for r in results:
        if r.report.truth_error is None:
            continue
        cells = [r.name]
        for k in PARAMETERS:
            e = r.report.truth(k, which)
            cells += [_fmt(e.mean_rel, pct=True), _fmt(e.rmse, 4), str(e.n)]
        rows.append(cells)
    return rows


def skipped_lines(results: list[MethodResult]) -> list[str]:
    """One bullet per skipped stage per method: what, why, the time saved and how it was found."""
    lines = []
    for r in results:
        for e in r.report.skipped:
            saved = e.saved_s
            how = "not measured" if e.saved_how is None else e.saved_how
            lines.append(f"- **{r.name}**: {e.stage}: {e.why}. Time saved: "
                         f"{_fmt(saved, 3) + ' s' if saved is not None else 'unknown'} ({how}).")
    return lines


def convergence_lines(results: list[MethodResult]) -> list[str]:
    """Every 'converged' statement in the methods' reports (their own fields; the common ones have none)."""
    lines = []
    for r in results:
        for path, value in find_key(r.report.extra, "converged"):
            lines.append(f"- **{r.name}**: {path} = {value}")
    return lines


def find_key(data: object, key: str, path: str = "") -> list[tuple[str, object]]:
    """(dotted path, value) of every occurrence of `key` in nested dicts and lists."""
    out: list[tuple[str, object]] = []
    if isinstance(data, dict):
        for k, v in data.items():
            p = f"{path}.{k}" if path else str(k)
            if k == key:
                out.append((p, v))
            out += find_key(v, key, p)
    elif isinstance(data, list):
        for i, v in enumerate(data):
            out += find_key(v, key, f"{path}[{i}]")
    return out


def note_shares(flags: np.ndarray) -> list[float]:
    """Share of surface pixels with each note of NOTE_NAMES set, in its order."""
    flags = np.asarray(flags, np.uint32)
    surface = overall_state(flags) != NO_SURFACE
    n = max(1, int(surface.sum()))
    return [float(((flags & bit) > 0)[surface].sum() / n) for bit in NOTE_NAMES]


def markdown(session: Session, results: list[MethodResult], held: dict[str, dict], figs: dict[str, str],
             notes: dict[str, str], mitsuba: dict[str, dict] | None = None) -> str:
    """The report text."""
    rig = session.rig
    lamps = results[0].report.lamps if results else ()
    out = [f"# refscan report: {session.object_name}", "",
           f"Session `{session.path}` ({rig.n_rows} x {rig.n_cols} pixels, scene {session.scene or '-'}); "
           f"captures used: {', '.join(map(str, lamps)) or '-'}; held out: "
           f"{', '.join(map(str, session.held_out)) or 'none'}; truth: "
           f"{'yes' if session.read_truth() is not None else 'no'}. Methods with results: "
           f"{', '.join(r.name for r in results) or 'none'}.", ""]
    if not results:
        out.append("No method has results yet: run `refscan estimate SESSION --methods ...` first.")
        return "\n".join(out) + "\n"
    out += ["## Image error (the paper's Table 3) and run time", "",
            "Mean and variance of |captured - re-rendered| summed over R, G, B, each capture scaled so that 255 is "
            "its own 99.9th percentile of usable (finite, unclipped) values, pooled over all captures used; "
            "relative RMSE on linear radiance, sqrt(sum (c - p)^2 / sum c^2). Re-rendered by each method's own "
            "forward model at estimation time.", ""]
    rows = []
    for r in results:
        img = r.report.image_error or ImageError(None, None, None)
        w = r.report.wall_s
        d_share, s_share = estimated_shares(r.flags)
        rows.append([r.name, _fmt(img.mean, 2), _fmt(img.variance, 1),
                     _fmt(img.relative_rmse, pct=True), _fmt(d_share, pct=True), _fmt(s_share, pct=True),
                     _fmt(w.get("method_total"), 2), _fmt(w.get("total"), 2)])
    out += [_table(["method", "mean", "variance", "relative RMSE", "rho_d estimated", "rho_s, sigma estimated",
                    "method s", "total s"], rows), "",
            "rho_d / rho_s, sigma estimated: share of surface pixels whose parameters come from their own "
            "observations (the rest are filled from neighbours, 3.2, or flagged not estimable).", ""]
    floors = [(r.name, r.report.floors) for r in results if r.report.floors is not None]
    if floors:
        def cells(e: ImageError | None) -> list[str]:
            return [_fmt(None if e is None else e.mean, 2), _fmt(None if e is None else e.relative_rmse, pct=True)]
        out += ["### Floors of the image error", "",
                "What a perfect estimate would score: `truth` is truth.exr's parameters rendered by the method's own "
                "forward model (the forward model's own error; none without truth), `noise` the expected error of "
                "the sensor's noise alone (the rig's noise model at each captured value).", "",
                _table(["method", "truth mean", "truth relative RMSE", "noise mean", "noise relative RMSE"],
                       [[name] + cells(f.truth) + cells(f.noise) for name, f in floors]), ""]
    out += ["## Notes in the flags", "",
            "Share of surface pixels whose flags carry each note (bits 16 and up, estimation/core/states.py; low "
            "normal confidence: docs/geometry.md).", "",
            _table(["method"] + list(NOTE_NAMES.values()),
                   [[r.name] + [_fmt(share, pct=True) for share in note_shares(r.flags)] for r in results]), ""]
    common = next((r.report.extra["table3"] for r in results if r.name == "photon" and r.report.extra.get("table3")),
                  None)
    if common:
        out += ["### The same, every method rendered by one renderer (as the paper's Table 3)", "",
                f"Rendered: {common['renderer']}. Method I's direct-only model can hide an albedo inflated by "
                "interreflection; rendered with all interreflections it cannot.", "",
                _table(["method", "mean", "variance", "relative RMSE"],
                       [[name, _fmt(e.get("mean"), 2), _fmt(e.get("variance"), 1),
                         _fmt(e.get("relative_rmse"), pct=True)] for name, e in common["methods"].items()]), ""]
    for which, label in (("estimated", "over each parameter's own estimated pixels"),
                         ("all", "over all surface pixels (filled ones included)")):
        rows = truth_rows(results, which)
        if rows:
            out += [f"## Parameter error against truth.exr, {label}", "",
                    "Mean relative error (truths below 0.01 skipped), RMSE (units of the parameter: 1, 1, rad) "
                    "and pixel count; sigma only where the true rho_s > 0.", "",
                    _table(["method"] + [f"{k} {m}" for k in ("rho_d", "rho_s", "sigma")
                                         for m in ("rel", "RMSE", "n")], rows), ""]
    if held:
        out += ["## Held-out lamps (captured, not used for estimation)", "",
                "Each method's parameters predict the held-out captures; errors on linear radiance over the "
                "surface pixels whose capture is finite and unclipped (filled points included). mean abs: mean "
                "|c - p| over all channels; relative RMSE as above; PSNR = 10 log10(peak^2 / MSE), peak = the "
                "largest such captured value; scale-invariant PSNR: the same after multiplying each channel of "
                "the prediction by its least-squares optimal factor (as Stanford-ORB does), pooled over the "
                "held-out lamps.", ""]
        rows = [[m, ", ".join(map(str, h["lamps"])), h["forward"], _fmt(h["mean_abs"], 5),
                 _fmt(h["relative_rmse"], pct=True), _fmt(h["psnr"], 2), _fmt(h["si_psnr"], 2),
                 ", ".join(f"{s:.3f}" for s in (h["scale"] or []))] for m, h in held.items()]
        out += [_table(["method", "lamps", "prediction", "mean abs", "relative RMSE", "PSNR dB", "SI-PSNR dB",
                        "optimal scale R, G, B"], rows), ""]
    if mitsuba is not None and not mitsuba:
        out += ["## Held-out lamps re-rendered by Mitsuba (independent forward model)", "",
                "Nothing to re-render: the session has no held-out captures (`refscan simulate --held-out`).", ""]
    if mitsuba:
        out += ["## Held-out lamps re-rendered by Mitsuba (independent forward model)", "",
                "Each method's parameters on the range-derived mesh (as `refscan export` builds it), rendered by "
                "Mitsuba 3's `path` integrator with all interreflections (max_depth = the capture's bounces + 2) "
                "and refscan's RIG BSDF, along the rig's pixel-centre rays with the lamp at its position for each "
                "column; no estimator shares this forward model. Metrics as in the table above, over the usable "
                "pixels whose ray (nudged by 2e-5 of a pixel off its vertex, in whichever diagonal direction works) "
                "meets its own vertex on a front face of the mesh (scored); missed: usable pixels where no nudge "
                "does (at the mesh's boundary or a fold). "
                "Row truth.exr (simulated sessions): the true parameters on the same mesh, "
                "rendered the same way: the error the range-derived mesh and the Monte Carlo noise alone cost.", ""]
        rows = [[m, ", ".join(map(str, h["lamps"])), h["renderer"], str(h["n"]), str(h["missed"]),
                 _fmt(h["mean_abs"], 5),
                 _fmt(h["relative_rmse"], pct=True), _fmt(h["psnr"], 2), _fmt(h["si_psnr"], 2)]
                for m, h in mitsuba.items()]
        out += [_table(["method", "lamps", "renderer", "scored", "missed", "mean abs", "relative RMSE", "PSNR dB",
                        "SI-PSNR dB"], rows), ""]
    out += ["## Wall time per stage (s)", ""]
    stages: list[str] = []
    for r in results:
        stages += [k for k in r.report.wall_s if k not in stages]
    out += [_table(["stage"] + [r.name for r in results],
                   [[s] + [_fmt(r.report.wall_s.get(s), 3) for r in results] for s in stages]), ""]
    lines = skipped_lines(results)
    out += ["## Stages left out", "", *(lines or ["- none"]), ""]
    conv = convergence_lines(results)
    if conv:
        out += ["## Interreflection solvers", "", *conv, ""]
    out += ["## Figures", ""]
    for key, file in figs.items():
        out += [f"![{key}]({file})", "", notes[key], ""]
    return "\n".join(out) + "\n"


# ---------------------------------------------------------------- the command


def expected_figures(session: Session, results: list[MethodResult]) -> int:
    """How many figures write_report draws for these results (for its progress fraction)."""
    if not results:
        return 0
    curves = sum(1 for r in results if iteration_series(r.report.extra.get("iterations")))
    held = any(p in session.captured_lamps() for p in session.held_out)
    return 4 + len(results) + curves + int(held)


def write_report(session_path: str | Path, out: str | Path | None = None,
                 cfg: EstimationConfig | None = None, *, events: EstimationSink | None = None,
                 mitsuba: RerenderSettings | None = None) -> ReportOutcome:
    """Write report.md, summary.json and the figures for a session's recorded results.

    mitsuba: also re-render the held-out lamps with Mitsuba (app/quality/mitsuba_rerender.py; MitsubaUnavailable,
    before anything is written, where the extra is not installed).

    events receives the report's stages as EstimationEvents (stage REPORT, the last one DONE): reading the
    results at 0, the held-out predictions at 5%, the Mitsuba re-render (where asked) at 7%, each figure written
    at 10% + 85% of the figures done, the summary and report.md at 95%.
    """
    if mitsuba is not None:
        require_mitsuba(mitsuba)
    em = emitter(events)
    em.emit(Stage.REPORT, "reading the results")
    session = Session.open(session_path)
    folder = report_dir(session, out)
    folder.mkdir(parents=True, exist_ok=True)
    cfg = cfg or load_estimation_config()
    results = load_results(session)
    truth = session.read_truth()
    em.emit(Stage.REPORT, "held-out lamps", at=0.05)
    held = heldout(session, results, cfg)
    held_mitsuba = None
    if mitsuba is not None:
        em.emit(Stage.REPORT, "held-out lamps re-rendered by Mitsuba", at=0.07)
        sets = {r.name: r.params for r in results}
        if truth is not None and results:      # the floor: the true parameters on the same range-derived mesh
            sets[TRUTH_ROW] = {"rho_d": truth[0], "rho_s": truth[1], "sigma": truth[2]}
        held_mitsuba = mitsuba_heldout(session, sets, mitsuba)
    figs: dict[str, str] = {}
    notes: dict[str, str] = {}
    written: list[Path] = []
    n_figures = max(1, expected_figures(session, results))

    def emit(key: str, fig: Figure, note: str) -> None:
        name = f"fig_{key}.png"
        written.append(save_figure(fig, folder / name))
        figs[key], notes[key] = name, note
        em.emit(Stage.REPORT, f"wrote {name}", at=0.1 + 0.85 * len(written) / n_figures)

    if results:
        emit("wall_time", wall_figure({r.name: r.report.wall_s for r in results}),
             "Wall time of each method's run, stacked by stage (seconds, as recorded in results/<method>/"
             "report.json wall_s; not normalised).")
        points = {r.name: [(float(r.report.wall_s["total"]), 100 * float(r.report.image_error.relative_rmse))]
                  for r in results if r.report.image_error and r.report.image_error.relative_rmse is not None}
        emit("error_vs_time", pareto_figure(points, "relative RMSE of re-rendered captures (%)",
                                            "error against run time"),
             "Relative RMSE of the re-rendered captures (Table 3's last column, in %) against the total wall time "
             "of each method's run (s); not normalised.")
        for r in results:
            series = iteration_series(r.report.extra.get("iterations"))
            if series:
                emit(f"iterations_{r.name}", iteration_figure(r.name, series),
                     f"Fig. 24 style: the error measures {r.name} recorded per iteration (report.json "
                     "'iterations'; 'error' is its relative image error, see its docs), each on its own axis as "
                     "recorded (log axis where it spans more than a factor 100), not normalised; the last panel: "
                     "the error against the elapsed time of the iterations.")
        for r in results:
            emit(f"params_{r.name}", param_figure(session, r.name, r.params, r.flags, truth),
                 "Fig. 10/11 style. rho_d: the linear albedo clipped to [0, 1] and sRGB-encoded for display; "
                 "rho_s: mean of its R, G, B, colour scale 0 to the 99.5th percentile of estimate and truth "
                 "together; sigma in radians, 0 to the 99.5th percentile of estimate and truth; state: the overall "
                 "state of each pixel's flags. White/blank: no surface. Row 0 (z_min) at the bottom.")
        lamps = results[0].report.lamps or session.captured_lamps()
        lamp = int(lamps[0])
        diffs, top = difference_images(session, results, lamp, cfg)
        emit("difference", difference_figure(session, diffs, lamp, f"captured - re-rendered, lamp {lamp} (used)"),
             f"Fig. 22/23 style: |captured - re-rendered| summed over R, G, B for lamp {lamp}, on Table 3's scale "
             f"(255 = that capture's 99.9th percentile, {top:.4g} in linear radiance); one colour scale for all "
             "methods, 0 to the 99th percentile of their differences. Re-rendered from params.exr with "
             + "; ".join(f"{r.name}: {forward_name(r.name)}" for r in results)
             + ". Blank: no surface, or the capture is NaN, inf or clipped there.")
        for h_lamp in [p for p in session.held_out if p in session.captured_lamps()][:1]:
            diffs, top = difference_images(session, results, h_lamp, cfg)
            emit("difference_heldout", difference_figure(session, diffs, h_lamp,
                                                         f"captured - predicted, held-out lamp {h_lamp}"),
                 f"As the figure above, for held-out lamp {h_lamp} (not used for estimation; 255 = {top:.4g}).")
        rows = [(r.name, relit_images(session, r.params)) for r in results]
        if truth is not None:
            rows.append(("truth", relit_images(session, {"rho_d": truth[0], "rho_s": truth[1], "sigma": truth[2]})))
        fig, exposure = relit_figure(session, rows, relight_lights(session), RELIGHT_VIEW_DEG)
        rig = session.rig
        emit("relit", fig, "Fig. 25 style: the scanned surface with each parameter set (the last row: truth.exr, "
             f"where present), seen by an orthographic camera from azimuth {RELIGHT_VIEW_DEG:g} deg "
             f"({RELIGHT_SIZE} x {RELIGHT_SIZE} rays over the object cylinder, parameters interpolated across each "
             "grid triangle), under a point light of intensity 1 at "
             f"{rig.r_lamp:.2f} m from the axis and height {rig.z_c + 0.05:.2f} m at "
             f"{', '.join(f'{a:+d}' for a in RELIGHT_AZIMUTHS_DEG)} deg from the view, and one above the object at "
             f"z = {rig.z_max + 0.15:.2f} m; direct light of eq. 1 with shadow rays (app/methods/relight.py). "
             f"Every panel shows linear radiance divided by {exposure:.4g} (the 99.5th percentile of the lit pixels "
             "of all panels), clipped to [0, 1], sRGB-encoded: panels are comparable across rows and columns.")
    summary = {"session": str(session.path), "methods": [r.name for r in results], "held_out": held,
               "figures": figs,
               "table3": {r.name: None if r.report.image_error is None else r.report.image_error.to_json()
                          for r in results},
               "table3_photon_rendered": next((r.report.extra["table3"]["methods"] for r in results
                                               if r.name == "photon" and r.report.extra.get("table3")), None),
               "wall_s": {r.name: r.report.wall_s for r in results},
               **({} if held_mitsuba is None else {"held_out_mitsuba": held_mitsuba}),
               "skipped": {r.name: [e.to_json() for e in r.report.skipped] for r in results}}
    em.emit(Stage.REPORT, "summary.json and report.md", at=0.95)
    atomic.write_text(folder / "summary.json", json.dumps(_plain(summary), indent=2, allow_nan=False) + "\n")
    md = folder / "report.md"
    atomic.write_text(md, markdown(session, results, held, figs, notes, held_mitsuba))
    em.done(f"wrote {md}")
    return ReportOutcome(md, tuple(written), summary)


def _plain(value: object) -> object:
    """JSON-safe copy: non-finite floats to None, tuples to lists, numpy scalars to Python."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def format_outcome(outcome: ReportOutcome) -> str:
    """What `refscan report` prints."""
    s = outcome.summary
    lines = [f"report: {outcome.path} ({len(outcome.figures)} figures) for {', '.join(s['methods']) or 'no method'}"]
    for m, h in s["held_out"].items():
        lines.append(f"  held-out lamps {h['lamps']}: {m} relative RMSE {_fmt(h['relative_rmse'], pct=True)}, "
                     f"PSNR {_fmt(h['psnr'], 2)} dB, SI-PSNR {_fmt(h['si_psnr'], 2)} dB")
    for m, h in s.get("held_out_mitsuba", {}).items():
        lines.append(f"  held-out lamps {h['lamps']} re-rendered by Mitsuba: {m} relative RMSE "
                     f"{_fmt(h['relative_rmse'], pct=True)}, PSNR {_fmt(h['psnr'], 2)} dB")
    return "\n".join(lines)
