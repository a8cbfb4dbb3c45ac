"""The `refscan` command line."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from app.acquisition import planning, scan
from app.acquisition.devices import load_lab
from app.acquisition.simulate import RENDERERS, SimOptions, parse_lamps, simulate_session
from app.cli import export as export_cli
from app.cli import quality as quality_cli
from app.cli import scan as scan_cli
from app.cli.progress import ProgressBar, event_lines
from app.configs import rig_for
from app.image_size import check_fits, check_side
from app.methods.method_report import Coverage, ImageError, MethodReport
from app.methods.pipeline import METHODS, estimate_session, load_estimation_config, parse_methods, with_variant
from app.quality import bench, bench_acquire, crosscheck, geometry_check, sweep
from app.quality.report import format_outcome, write_report
from app.session.store import Session, software_version
from estimation.core.rig import MIN_COLS, MIN_ROWS
from estimation.planning.planner import CLASSIFICATIONS, PLANNERS
from sim.mitsuba.runtime import MitsubaUnavailable, load_mitsuba
from sim.scenes import SCENE_NAMES

# --rows/--cols help of simulate and plan (app.cli.scan words its own for scan and sim-lab).
SIZE_HELP = ("image {side}, >= {minimum} and within the machine's memory (docs/acquisition.md, Image size); "
             "default: the rig's")


class UsageError(ValueError):
    """A mistake in what the user asked for."""


def _add_sim_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rig", help="rig TOML (default configs/rig.toml)")
    p.add_argument("--rows", type=int, help=SIZE_HELP.format(side="rows", minimum=MIN_ROWS))
    p.add_argument("--cols", type=int, help=SIZE_HELP.format(side="columns", minimum=MIN_COLS))
    p.add_argument("--spp", type=int, default=16, help="indirect paths per pixel, >= 1 (default 16)")
    p.add_argument("--bounces", type=int, default=3, help="reflections after the first, >= 0; 0 = direct only")
    p.add_argument("--noise", choices=("none", "default"), default="default", help="sensor noise model")
    p.add_argument("--seed", type=int, default=0, help="random seed of renders and sensor noise, >= 0 (default 0)")
    p.add_argument("--range-noise", type=float, default=0.0,
                   help="sd in metres of Gaussian range noise along each ray, >= 0 (default 0: exact ranges)")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every sub-command."""
    ap = argparse.ArgumentParser(prog="refscan", description="Digitise how real objects reflect light.")
    ap.add_argument("--version", action="version", version=f"refscan {software_version()}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("simulate", help="render a built-in scene into a new session (with truth.exr)")
    p.add_argument("--scene", required=True, help=f"one of: {', '.join(SCENE_NAMES)}")
    p.add_argument("--lamps", default="all", help="'all' or a comma list such as 0,5,11")
    p.add_argument("--held-out", default="", help="extra lamps captured but not used for estimation")
    p.add_argument("--out", required=True, help="new session directory")
    scan_cli.add_provenance_args(p)
    p.add_argument("--renderer", choices=RENDERERS, default="refscan",
                   help="refscan's own path tracer (default) or Mitsuba 3's path integrator (the optional extra: "
                        'python -m pip install "refscan[mitsuba]"; docs/simulator.md)')
    _add_sim_args(p)

    p = sub.add_parser("info", help="print what a recorded session holds")
    p.add_argument("session")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("estimate", help="estimate reflectance of a recorded session (writes results/<method>/)")
    p.add_argument("session")
    p.add_argument("--methods", default="local", help="comma list of local (I), radiosity (II), photon (III)")
    p.add_argument("--variant", choices=("paper", "robust", "joint"),
                   help="paper: the paper's method for each method run; robust: method I's joint weighted fit; "
                        "joint: method III's joint solver (default: configs/estimation.toml)")
    p.add_argument("--config", help="estimation TOML (default configs/estimation.toml)")
    p.add_argument("--json", action="store_true", help="print the report objects as JSON")

    p = sub.add_parser("plan", help="choose the lamps to capture from the range scan (paper 2.3, Table 1, Fig. 8)")
    p.add_argument("session", nargs="?", help="session directory: plans from its range.exr, writes session.toml")
    p.add_argument("--scene", help=f"plan a built-in scene (simulates its range scan): {', '.join(SCENE_NAMES)}")
    p.add_argument("--rig", help="rig TOML for --scene (default configs/rig.toml)")
    p.add_argument("--rows", type=int, help="for --scene: " + SIZE_HELP.format(side="rows", minimum=MIN_ROWS))
    p.add_argument("--cols", type=int, help="for --scene: " + SIZE_HELP.format(side="columns", minimum=MIN_COLS))
    p.add_argument("--config", help="estimation TOML (default configs/estimation.toml, section [planner])")
    p.add_argument("--planner", choices=PLANNERS, help="default: the config's planner.method")
    p.add_argument("--classify", choices=CLASSIFICATIONS, help="default: the config's planner.classify")
    p.add_argument("--shadows", choices=("auto", "on", "off"), default="auto",
                   help="shadow rays: auto skips them on a convex surface")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", metavar="FILE.png", help="write the Fig. 8 coverage curves")
    p.add_argument("--sd-map", metavar="FILE.png", help="write the map of predicted standard deviations")

    scan_cli.add_scan_parser(sub)
    scan_cli.add_sim_lab_parser(sub)
    quality_cli.add_parsers(sub)
    export_cli.add_parser(sub)

    p = sub.add_parser("demo", help="run the main job on the simulated default")
    p.add_argument("--out", help="where to write the demo session (default: a new folder under ./refscan-demo)")

    p = sub.add_parser("bench", help="measure speed (and errors) on this machine")
    p.add_argument("--sim", action="store_true", help="the forward simulator")
    p.add_argument("--plan", action="store_true", help="the lamp planner on every scene at 256x256")
    p.add_argument("--json", action="store_true", help="one JSON document")
    p.add_argument("--estimate", action="store_true", help="the estimation methods on a simulated session")
    p.add_argument("--acquire", action="store_true",
                   help="acquisition over the simulated lab: a 12-lamp session at 128x128, overhead per lamp")
    p.add_argument("--scene", default="duck", help="scene of the --estimate session (default duck)")
    p.add_argument("--size", type=int, default=256, help="rows and columns of the --estimate session (>= 3, within "
                   "the machine's memory: docs/acquisition.md, Image size)")
    p.add_argument("--repeat", type=int, default=3, help="runs per figure (>= 1); medians are reported")
    p.add_argument("--rays", default="", help="with --estimate: also run method II at these rays per patch "
                   "(e.g. 16,64,256): error against run time")
    p.add_argument("--photons", default="", help="with --estimate: also run method III at these photon counts "
                   "per lamp, e.g. 100000,400000,1600000 (error against run time); COUNT:BINS also sets the lamp-angle "
                   "bins of that run, e.g. 1600000:32")
    p.add_argument("--sweep", metavar="SESSION_OR_SCENE", help="sweep every method's quality knob on a recorded "
                   "session (left untouched) or a simulated scene: wall time and errors per setting")
    p.add_argument("--plot", help="with --sweep: the error-against-run-time plot (PNG)")
    p.add_argument("--geometry", action="store_true", help="the direct model at the true parameters on the "
                   "range-derived surface against the simulator's direct render, every scene (docs/simulator.md)")
    p.add_argument("--geometry-size", type=int, default=geometry_check.GEOMETRY_SIZE,
                   help=f"rows and columns of the --geometry scans (default {geometry_check.GEOMETRY_SIZE})")
    p.add_argument("--geometry-range-noise", type=float, default=0.0, metavar="SD",
                   help="Gaussian range noise (m) along each ray of the --geometry scans (default 0)")
    p.add_argument("--crosscheck", action="store_true",
                   help="refscan's renderer against Mitsuba 3's on every built-in scene (range, direct, GI) and their "
                        "speed side by side (needs the extra refscan[mitsuba]; docs/simulator.md)")

    p = sub.add_parser("gui", help="the operator GUI (PySide6); --screenshot renders one view to a PNG")
    p.add_argument("session", nargs="?", help="a recorded session to open")
    p.add_argument("--lab", help="lab TOML (default configs/lab-sim.toml); with --screenshot, connect to it first")
    p.add_argument("--screenshot", metavar="FILE.png", help="render the window offscreen to a PNG and exit")
    p.add_argument("--view", default="plan", choices=("range", "plan", "capture", "estimate", "results", "relight"),
                   help="the view shown in the screenshot (default plan)")
    return ap


def cmd_simulate(a: argparse.Namespace) -> int:
    """refscan simulate."""
    if a.scene not in SCENE_NAMES:
        raise UsageError(f"unknown scene {a.scene!r}; choose one of: {', '.join(SCENE_NAMES)}")
    rig = rig_for(a.rig, a.rows, a.cols)
    lamps = parse_lamps(a.lamps, rig.n_lamps)
    held = parse_lamps(a.held_out, rig.n_lamps) if a.held_out.strip() else []
    opts = SimOptions(spp=a.spp, bounces=a.bounces, noise=a.noise, seed=a.seed, range_noise=a.range_noise,
                      renderer=a.renderer)
    if opts.renderer == "mitsuba":
        load_mitsuba()   # a missing extra is one line before anything is shown or written
    total = len(lamps) + len([p for p in held if p not in lamps])
    with ProgressBar(total, f"simulate {a.scene}") as bar:
        session = simulate_session(a.out, a.scene, lamps, rig, opts, held,
                                   progress=lambda k, n, lamp: bar.update(k, f"lamp {lamp}"), operator=a.operator,
                                   notes=a.notes)
    print(f"wrote session {session.path} ({rig.n_rows}x{rig.n_cols}, {total} captures)")
    return 0


def format_info(info: dict) -> str:
    """Session summary lines."""
    rows = [
        ("session", info["path"]), ("id", info["id"] or "- (recorded before ids)"), ("object", info["object"]),
        ("operator", info["operator"] or "-"), ("notes", " ".join(info["notes"].split()) or "-"),
        ("created", info["created"]),
        ("software", f"refscan {info['software_version']} (format {info['format_version']})"),
        ("size", "x".join(map(str, info["size"]))),
        ("scene", info["scene"] or "-"),
        ("range", "yes" if info["range"] else "missing"),
        ("planned", ",".join(map(str, info["planned"])) or "-"),
        ("captured", f"{len(info['captured'])}: " + (",".join(map(str, info["captured"])) or "-")),
        ("held out", ",".join(map(str, info["held_out"])) or "-"),
        ("damaged", ",".join(map(str, info["damaged"])) or "-"),
        ("missing", ",".join(map(str, info["missing"])) or "-"),
        ("truth", "yes" if info["truth"] else "no"),
        ("results", ",".join(info["results"]) or "-"),
        ("bytes", f"{info['bytes']:,}"),
    ]
    return "\n".join(f"{k:>9}: {v}" for k, v in rows)


def cmd_info(a: argparse.Namespace) -> int:
    """refscan info."""
    info = Session.open(a.session).info()
    print(json.dumps(info, indent=2) if a.json else format_info(info))
    return 0


def format_reports(reports: dict[str, MethodReport]) -> str:
    """The error/time table of the methods run (Table 3 style image error, truth errors where known)."""
    head = (f"{'method':<10} {'wall s':>8} {'img mean':>9} {'img var':>9} {'rel RMSE':>9} "
            f"{'rho_d err':>9} {'rho_s err':>9} {'sigma err':>9} {'estimated':>9} {'rho_d own':>9} {'lobe own':>9}")
    lines = [head, "-" * len(head)]

    def pct(x: float | None) -> str:
        return f"{100 * x:8.2f}%" if x is not None else f"{'-':>9}"

    def num(x: float | None) -> str:
        return f"{x:9.3f}" if x is not None else f"{'-':>9}"

    def own(c: Coverage | None) -> float | None:
        return None if c is None else c.estimated

    for name, r in reports.items():
        img = r.image_error or ImageError(None, None, None)     # None: no usable pixel to re-render
        rel = [r.truth_rel(k) for k in ("rho_d", "rho_s", "sigma")]
        lines.append(f"{name:<10} {r.wall_s['total']:8.2f} {num(img.mean)} {num(img.variance)} "
                     f"{pct(img.relative_rmse)} {pct(rel[0])} {pct(rel[1])} {pct(rel[2])} "
                     f"{pct(r.coverage.estimated)} {pct(own(r.diffuse_coverage))} {pct(own(r.specular_coverage))}")
    floors = {name: r.floors for name, r in reports.items() if r.floors is not None}
    if floors:
        lines += ["", "floors: what a perfect estimate scores",
                  f"{'':<10} {'method':<10} {'truth img':>9} {'truth RMSE':>10} {'noise img':>9} {'noise RMSE':>10}"]
        for name, f in floors.items():
            t, n = f.truth or ImageError(None, None, None), f.noise or ImageError(None, None, None)
            lines.append(f"{'floor':<10} {name:<10} {num(t.mean)} {pct(t.relative_rmse):>10} {num(n.mean)} "
                         f"{pct(n.relative_rmse):>10}")
    lines.append("img mean/var: |captured - re-rendered| summed over RGB, 0-255 = each capture's 99.9th percentile;"
                 " re-rendered by each method's own forward model; parameter errors: mean relative, over estimated "
                 "pixels; estimated: both states from the pixel's own observations, rho_d own / lobe own: the diffuse"
                 " / specular state alone; floors: truth.exr through the method's own forward model, and the sensor "
                 "noise alone (what a perfect estimate would score)")
    table = reports["photon"].extra.get("table3") if "photon" in reports else None
    if table:
        lines += ["", "Table 3 as the paper: every method's estimate rendered with all interreflections by method "
                  "III's photon map", f"{'method':<10} {'img mean':>9} {'img var':>9} {'rel RMSE':>9}"]
        for name, e in table["methods"].items():
            lines.append(f"{name:<10} {e['mean']:9.3f} {e['variance']:9.3f} {pct(e['relative_rmse'])}")
    return "\n".join(lines)


def cmd_estimate(a: argparse.Namespace) -> int:
    """refscan estimate."""
    methods = parse_methods(a.methods)
    cfg = load_estimation_config(a.config)
    cfg = with_variant(cfg, a.variant)
    session = Session.open(a.session)
    reports = estimate_session(session, methods, cfg, events=None if a.json else event_lines("estimate"))
    print(json.dumps({m: r.to_json() for m, r in reports.items()}, indent=2) if a.json else format_reports(reports))
    return 0


def cmd_plan(a: argparse.Namespace) -> int:
    """refscan plan."""
    for png in (a.plot, a.sd_map):
        if png:
            planning.png_path(png)
    outcome = planning.plan_source(a.session, a.scene, config=a.config, rig=a.rig, rows=a.rows, cols=a.cols,
                                   planner=a.planner, classify=a.classify,
                                   shadows={"auto": None, "on": True, "off": False}[a.shadows],
                                   want_sd=bool(a.sd_map))
    if a.plot:
        planning.plot_coverage(outcome, a.plot)
    if a.sd_map:
        planning.plot_sd_map(outcome, a.sd_map)
    print(json.dumps(outcome.report, indent=2) if a.json else planning.format_report(outcome.report))
    return 0


def cmd_demo(a: argparse.Namespace) -> int:
    """refscan demo: scan the duck in the simulated lab (range, plan, captures), estimate with every method, report."""
    out = Path(a.out) if a.out else Path("refscan-demo") / time.strftime("%Y%m%d-%H%M%S")
    setup = scan.prepare(scan.ScanRequest(out=out, scene="duck", rows=96, cols=96, seed=1, spp=8, bounces=2,
                                          noise="default", held_out=(28,)))  # lamp 28 checks the estimate
    session, acquired = scan.run(setup, scan_cli.ProgressView(), scan_seconds=0.1, progress_steps=2)  # a quick turn
    if acquired.plan_report is not None:
        print(planning.format_report(acquired.plan_report))
    print(format_info(Session.open(session.path).info()))
    reports = estimate_session(session, list(METHODS), load_estimation_config(), events=event_lines("demo: estimate"))
    print("demo: writing the report", file=sys.stderr)
    outcome = write_report(session.path)
    print(format_reports(reports))
    print(format_outcome(outcome))
    return 0


def cmd_gui(a: argparse.Namespace) -> int:
    """refscan gui (imports Qt only when asked)."""
    from app.gui.launch import run  # lazy: Qt (PySide6) is loaded only when the GUI is asked for

    if a.lab is not None:
        load_lab(a.lab)   # a bad lab file is a one-line error (exit 2) before any window opens
    return run(a.session, a.lab, a.screenshot, a.view)


def parse_counts(text: str, option: str) -> tuple[int, ...]:
    """'100000,400000' -> (100000, 400000) for a bench sweep option; a bad value is a one-line error."""
    try:
        counts = tuple(int(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise ValueError(f"{option} must be comma-separated integers, not {text!r}") from None
    if any(k < 1 for k in counts):
        raise ValueError(f"{option}: {text!r} has a value below 1")
    return counts


def parse_photon_settings(text: str) -> tuple[tuple[int, int | None], ...]:
    """'400000,1600000:32' -> ((400000, None), (1600000, 32)): photons per lamp, optionally ':' lamp-angle bins
    (None: the config's); a bad value is a one-line error."""
    out = []
    for item in (t.strip() for t in text.split(",") if t.strip()):
        count, _, bins = item.partition(":")
        (k,) = parse_counts(count, "--photons") or (0,)
        b = parse_counts(bins, "--photons bins")[0] if bins else None
        if k < 1:
            raise ValueError(f"--photons: {item!r} has no photon count")
        out.append((k, b))
    return tuple(out)


def check_bench_numbers(size: int, repeat: int) -> None:
    """bench's --size (a square image this machine can hold) and --repeat (>= 1), before anything runs."""
    check_side(size, "--size", MIN_COLS)
    check_fits(rig_for(None).with_size(size, size))
    if repeat < 1:
        raise UsageError(f"--repeat {repeat} is invalid; expected an integer >= 1 (runs per figure)")


def cmd_bench(a: argparse.Namespace) -> int:
    """refscan bench: the parts asked for (--sim, --plan, --estimate, --acquire, --geometry; all but --sweep when none
    is given)."""
    check_bench_numbers(a.size, a.repeat)
    if a.geometry:
        if a.geometry_size < MIN_COLS:
            raise UsageError(f"--geometry-size {a.geometry_size} is invalid; expected an integer >= {MIN_COLS}")
        check_fits(rig_for(None).with_size(a.geometry_size, a.geometry_size))
        if not math.isfinite(a.geometry_range_noise) or a.geometry_range_noise < 0:
            raise UsageError(f"--geometry-range-noise {a.geometry_range_noise} is invalid; expected metres >= 0")
    every = not (a.sim or a.plan or a.estimate or a.acquire or a.sweep or a.geometry or a.crosscheck)
    result: dict = {"machine": bench.machine()}
    parts = [
        ("sim", a.sim, lambda: bench.bench_sim(rig_for(None), repeat=a.repeat), bench.format_sim),
        ("plan", a.plan, lambda: bench.bench_plan(rig_for(None), repeat=a.repeat), bench.format_plan),
        ("estimate", a.estimate, lambda: bench.bench_estimate(rig_for(None), scene=a.scene, size=a.size,
                                                              repeat=a.repeat, rays=parse_counts(a.rays, "--rays"),
                                                              photons=parse_photon_settings(a.photons)),
         bench.format_estimate),
        ("acquire", a.acquire, lambda: bench_acquire.bench_acquire(repeat=a.repeat), bench_acquire.format_acquire),
        ("geometry", a.geometry, lambda: geometry_check.bench_geometry(rig_for(None), size=a.geometry_size,
                                                                    range_noise_sd=a.geometry_range_noise),
         geometry_check.format_geometry),
        ("sweep", a.sweep, lambda: sweep.run_sweep(a.sweep, rig_for(None), size=min(a.size, 128), plot=a.plot),
         sweep.format_sweep),
        ("crosscheck", a.crosscheck, lambda: crosscheck.run_crosscheck(rig_for(None), repeat=a.repeat),
         crosscheck.format_crosscheck),
    ]
    for name, asked, run, fmt in parts:
        if asked or (every and name not in ("sweep", "crosscheck")):
            result[name] = run()
            if not a.json:
                print(fmt(result[name]), flush=True)
    result["peak_rss_mb"] = round(bench.peak_rss_mb(), 1)
    print(json.dumps(result, indent=2) if a.json else f"peak memory: {result['peak_rss_mb']:.0f} MB")
    return 0


COMMANDS = {"simulate": cmd_simulate, "info": cmd_info, "estimate": cmd_estimate, "plan": cmd_plan,
            "demo": cmd_demo, "bench": cmd_bench, "scan": scan_cli.cmd_scan, "sim-lab": scan_cli.cmd_sim_lab,
            "gui": cmd_gui, **quality_cli.COMMANDS, **export_cli.COMMANDS}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: run a sub-command; user mistakes print one line to stderr and exit 2."""
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except KeyboardInterrupt:
        print("refscan: interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError, MitsubaUnavailable) as e:
        if os.environ.get("REFSCAN_DEBUG"):
            raise
        print(f"refscan: error: {str(e).splitlines()[0] if str(e) else type(e).__name__}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
