"""`refscan bench`: speed (and, as the estimators land, error) of the project's stages on this machine."""

from __future__ import annotations

import dataclasses
import os
import platform
import resource
import statistics
import tempfile
import time
from pathlib import Path

from app.acquisition import planning
from app.acquisition.simulate import SimOptions, simulate_session
from app.methods.method_report import MethodReport
from app.methods.pipeline import METHODS, estimate_session, load_estimation_config
from app.session.store import Session
from estimation.core.rig import RigConfig
from sim.render import Renderer, RenderSettings
from sim.scenes import SCENE_NAMES, get_scene

# The standard capture: the concave vfold (the case with the most interreflection), the centre lamp.
SIM_SCENE, SIM_LAMP, SIM_SPP, SIM_BOUNCES = "vfold", 29, 64, 3


def machine() -> dict:
    """What the figures were measured on."""
    return {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform(),
            "processor": platform.processor() or platform.machine()}


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, MB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench_sim(rig: RigConfig, sizes: tuple[int, ...] = (128, 256), repeat: int = 3) -> dict:
    """Seconds per full-GI capture of the standard scene at each size (median of `repeat`), and rays/s."""
    out = {"scene": SIM_SCENE, "lamp": SIM_LAMP, "spp": SIM_SPP, "bounces": SIM_BOUNCES, "repeat": repeat,
           "sizes": {}}
    for n in sizes:
        t0 = time.perf_counter()
        renderer = Renderer(get_scene(SIM_SCENE), rig.with_size(n, n))
        setup = time.perf_counter() - t0
        times, rays = [], []
        for k in range(repeat):
            before = renderer.tracer.rays_cast
            t0 = time.perf_counter()
            renderer.capture([SIM_LAMP], RenderSettings(spp=SIM_SPP, bounces=SIM_BOUNCES, seed=k))
            times.append(time.perf_counter() - t0)
            rays.append(renderer.tracer.rays_cast - before)
        med = statistics.median(times)
        out["sizes"][f"{n}x{n}"] = {
            "setup_s": round(setup, 3), "capture_s_median": round(med, 3),
            "capture_s_all": [round(t, 3) for t in times],
            "rays_per_capture": int(statistics.median(rays)), "object_pixels": int(renderer.primary.hit.sum()),
            "rays_per_s": round(statistics.median(rays) / med),
        }
    return out


def format_sim(result: dict) -> str:
    """Human-readable lines for bench_sim's result."""
    lines = [f"simulator: {result['scene']} lamp {result['lamp']}, {result['bounces']} bounces, "
             f"{result['spp']} spp, median of {result['repeat']}"]
    for size, r in result["sizes"].items():
        lines.append(f"  {size}: {r['capture_s_median']:.2f} s/capture, {r['rays_per_s'] / 1e6:.2f} Mrays/s "
                     f"({r['rays_per_capture'] / 1e6:.1f} M rays, {r['object_pixels']} object pixels)")
    return "\n".join(lines)


# The planner benchmark: every built-in scene, all 60 lamps, at this size.
PLAN_SIZE = 256


def _median_plan(r, rig: RigConfig, cfg, shadows: bool | None, repeat: int) -> dict:
    """Median seconds (total and per stage) of `repeat` plans of one range image."""
    reports = [planning.plan_range(r, rig, cfg, shadows).report for _ in range(max(1, repeat))]
    stages = {k: round(statistics.median(rep["timings"][k] for rep in reports), 3) for k in reports[0]["timings"]}
    last = reports[-1]
    return {"seconds_median": round(statistics.median(rep["seconds"] for rep in reports), 3),
            "seconds_all": [rep["seconds"] for rep in reports], "stages_median": stages,
            "shadows_skipped": last["shadows_skipped"], "shadow_rays": last["shadow_rays"],
            "n_selected": last["n_selected"]}


def bench_plan(rig: RigConfig, scenes: tuple[str, ...] | None = None, repeat: int = 3, size: int = PLAN_SIZE) -> dict:
    """Seconds to plan all lamps per scene at size^2 (range -> mesh -> shadows/classes -> greedy), medians.

    Convex scenes are also timed with shadow rays forced on, and every scene with the uncertainty planner.
    """
    rig = rig.with_size(size, size)
    base = planning.load_planner_config()
    paper = planning.with_choices(base, "paper", "paper")
    unc = planning.with_choices(base, "uncertainty", "paper")
    out = {"size": f"{size}x{size}", "lamps": rig.n_lamps, "repeat": repeat, "scenes": {}}
    for name in scenes or SCENE_NAMES:
        r = planning.scene_range(name, rig)
        entry = {"paper": _median_plan(r, rig, paper, None, repeat)}
        if entry["paper"]["shadows_skipped"]:
            entry["paper_shadows_forced"] = _median_plan(r, rig, paper, True, repeat)
        entry["uncertainty"] = _median_plan(r, rig, unc, None, repeat)
        out["scenes"][name] = entry
    return out


def format_plan(result: dict) -> str:
    """Human-readable lines for bench_plan's result."""
    lines = [f"planner: {result['lamps']} lamps at {result['size']}, median of {result['repeat']} "
             "(mesh + observation geometry with shadow rays + greedy)"]
    for name, e in result["scenes"].items():
        p = e["paper"]
        shadows = ("shadow rays skipped (convex)" if p["shadows_skipped"]
                   else f"{p['shadow_rays'] / 1e6:.2f} M shadow rays")
        forced = (f", forced shadows {e['paper_shadows_forced']['seconds_median']:.2f} s"
                  if "paper_shadows_forced" in e else "")
        lines.append(f"  {name:<13} paper {p['seconds_median']:.2f} s ({p['n_selected']} lamps, {shadows}{forced}); "
                     f"uncertainty {e['uncertainty']['seconds_median']:.2f} s ({e['uncertainty']['n_selected']} lamps)")
    return "\n".join(lines)


def simulated_bench_session(out: Path, rig: RigConfig, scene: str, n_lamps: int, spp: int, bounces: int) -> Session:
    """A session of `scene` captured with the planner's first n_lamps lamps (noise on), for the estimate bench."""
    plan = planning.plan_range(planning.scene_range(scene, rig), rig, planning.load_planner_config())
    lamps = list(plan.report["selected"])[:n_lamps]
    extra = [p for p in range(rig.n_lamps) if p not in lamps]
    lamps += extra[: max(0, n_lamps - len(lamps))]
    return simulate_session(out, scene, lamps, rig, SimOptions(spp=spp, bounces=bounces, noise="default", seed=0))


def bench_estimate(rig: RigConfig, scene: str = "duck", size: int = 256, n_lamps: int = 12, repeat: int = 3,
                   methods: tuple[str, ...] | None = None, spp: int = 16, bounces: int = 3,
                   rays: tuple[int, ...] = (), photons: tuple[int | tuple[int, int | None], ...] = ()) -> dict:
    """Per-stage seconds (medians of `repeat`) and errors of each available method on a simulated session.

    Method II's form-factor cache is off, so every run pays for its rays. rays: also run method II alone at
    each of these rays_per_patch (error against run time, `radiosity_rays` in the result). photons: also run
    method III at each of these photon counts per lamp, from method II (`photon_counts` in the result); a
    (count, bins) pair also sets column_bins (key "count:bins"; bins None: the config's).
    """
    methods = tuple(methods or METHODS)
    cfg = load_estimation_config()
    cfg = dataclasses.replace(cfg, radiosity=dataclasses.replace(cfg.radiosity, cache=False))
    with tempfile.TemporaryDirectory(prefix="refscan-bench-") as tmp:
        t0 = time.perf_counter()
        session = simulated_bench_session(Path(tmp) / "session", rig.with_size(size, size), scene, n_lamps, spp,
                                          bounces)
        sim_s = time.perf_counter() - t0
        runs = [estimate_session(session, methods, cfg) for _ in range(repeat)]
        sweep = {k: [estimate_session(session, ["radiosity"], dataclasses.replace(
            cfg, radiosity=dataclasses.replace(cfg.radiosity, rays_per_patch=k)))["radiosity"] for _ in range(repeat)]
            for k in rays}
        photon_runs = {}
        for item in photons:
            count, bins = item if isinstance(item, tuple) else (item, None)
            ph = dataclasses.replace(cfg.photon, photons=count, column_bins=cfg.photon.column_bins
                                     if bins is None else bins)
            key = str(count) if bins is None else f"{count}:{bins}"
            photon_runs[key] = [estimate_session(session, ["radiosity", "photon"], dataclasses.replace(
                cfg, photon=ph))["photon"] for _ in range(repeat)]
    out = {"scene": scene, "size": f"{size}x{size}", "lamps": list(runs[0][methods[0]].lamps), "repeat": repeat,
           "simulate_s": round(sim_s, 2), "methods": {}}
    if sweep:
        out["radiosity_rays"] = {str(k): ray_sweep_entry(reps) for k, reps in sweep.items()}
    if photon_runs:
        out["photon_counts"] = {k: photon_sweep_entry(reps) for k, reps in photon_runs.items()}
    table = runs[0]["photon"].extra.get("table3") if "photon" in runs[0] else None
    if table:
        out["table3_photon_rendered"] = table["methods"]
    for m in methods:
        stages = runs[0][m].wall_s
        med = {k: round(statistics.median(r[m].wall_s[k] for r in runs), 4) for k in stages}
        rep = runs[0][m]
        img = rep.image_error
        out["methods"][m] = {
            "wall_s": med,
            "image_error": {"mean": img.mean, "variance": img.variance, "relative_rmse": img.relative_rmse},
            "truth_error_estimated": {k: rep.truth_rel(k) for k in ("rho_d", "rho_s", "sigma")},
            "coverage": rep.coverage.to_json(),
        }
    return out


def ray_sweep_entry(reports: list[MethodReport]) -> dict:
    """Medians of method II's time (total, form factors) and its errors at one ray count."""
    return {"total_s": round(statistics.median(r.wall_s["total"] for r in reports), 3),
            "form_factors_s": round(statistics.median(r.wall_s["form_factors"] for r in reports), 3),
            "rays": reports[0].extra["form_factors"]["rays"],
            "rho_d_mean_rel": reports[0].truth_rel("rho_d"),
            "image_relative_rmse": reports[0].image_error.relative_rmse}


def photon_sweep_entry(reports: list[MethodReport]) -> dict:
    """Medians of method III's own time (tracing, iterations; its initial values come from II) and its errors."""
    own = [r.wall_s["method_total"] - r.wall_s.get("initial", 0.0) for r in reports]
    first = reports[0]
    return {"photon_s": round(statistics.median(own), 3),
            "trace_s": round(statistics.median(r.wall_s.get("photon_trace", 0.0) for r in reports), 3),
            "iterations": first.extra.get("iterations_run", 0), "stored": first.extra.get("photons", {}).get("stored"),
            "rho_d_mean_rel": first.truth_rel("rho_d"),
            "image_mean": first.image_error.mean,
            "image_relative_rmse": first.image_error.relative_rmse}


def format_estimate(result: dict) -> str:
    """Human-readable lines for bench_estimate's result."""
    lines = [f"estimation: {result['scene']} {result['size']}, {len(result['lamps'])} captures, "
             f"median of {result['repeat']} (session simulated in {result['simulate_s']:.1f} s)"]
    for m, r in result["methods"].items():
        w = r["wall_s"]
        stages = ", ".join(f"{k} {v:.2f}" for k, v in w.items() if k not in ("total", "method_total"))
        img, te = r["image_error"], r["truth_error_estimated"]
        errs = ", ".join(f"{k} {100 * v:.2f}%" for k, v in te.items() if v is not None)
        lines.append(f"  {m}: total {w['total']:.2f} s, method {w['method_total']:.2f} s ({stages}); image error "
                     f"mean {img['mean']:.2f} var {img['variance']:.2f} rel RMSE {100 * img['relative_rmse']:.2f}%;"
                     f" truth (estimated pixels) {errs}")
    if result.get("table3_photon_rendered"):
        lines.append("  Table 3 as the paper (every method rendered by method III's photon map): " + ", ".join(
            f"{m} mean {e['mean']:.2f} var {e['variance']:.1f}" for m, e in result["table3_photon_rendered"].items()))
    for k, r in result.get("radiosity_rays", {}).items():
        rho = "" if r["rho_d_mean_rel"] is None else f"rho_d error {100 * r['rho_d_mean_rel']:.2f}%, "
        lines.append(f"  radiosity at {k} rays/patch: total {r['total_s']:.2f} s (form factors "
                     f"{r['form_factors_s']:.2f} s, {r['rays'] / 1e6:.1f} M rays); {rho}image rel RMSE "
                     f"{100 * r['image_relative_rmse']:.2f}%")
    for k, r in result.get("photon_counts", {}).items():
        rho = "" if r["rho_d_mean_rel"] is None else f"rho_d error {100 * r['rho_d_mean_rel']:.2f}%, "
        count, _, bins = k.partition(":")
        at = f"{int(count):,} photons/lamp" + (f", {bins} lamp-angle bins" if bins else "")
        lines.append(f"  photon at {at}: {r['photon_s']:.2f} s (trace {r['trace_s']:.2f} s, "
                     f"{r['iterations']} iterations); {rho}image mean {r['image_mean']:.2f}, rel RMSE "
                     f"{100 * r['image_relative_rmse']:.2f}%")
    return "\n".join(lines)
