"""The command-line side of `refscan scan` and `refscan sim-lab`: arguments, exit codes, messages."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TextIO

from app.acquisition import scan
from app.acquisition.devices import load_lab, run_sim_lab
from app.acquisition.errors import Interrupted, LampReadback
from app.acquisition.events import AcquisitionEvent, Stage
from app.acquisition.run import AcquisitionError
from app.acquisition.turntable import SimTurntable
from app.cli.progress import ProgressBar
from app.cli.signals import interrupts
from app.configs import configs_dir, rig_for
from estimation.core.rig import MIN_COLS, MIN_ROWS
from sim.scenes import SCENE_NAMES

EXIT_DEVICE = 1


class ProgressView:
    """Shows acquisition events on stderr: a line per stage, a ProgressBar over the captures."""

    def __init__(self, stream: TextIO | None = None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.bar: ProgressBar | None = None

    def __call__(self, event: AcquisitionEvent) -> None:
        """Show one event."""
        if event.stage == Stage.CAPTURE:
            if self.bar is None:
                self.bar = ProgressBar(event.n, "scan", self.stream).__enter__()
            if event.percent is None or self.bar.tty:
                self.bar.update(event.k, event.message)
            return
        if event.final and self.bar is not None:
            self.bar.__exit__(None, None, None)
            self.bar = None
        if event.percent is None:
            print(f"scan: {event.message}", file=self.stream, flush=True)


def lamp_list(text: str) -> tuple[int, ...]:
    """A comma list of lamp numbers ('' = none); ranges are checked against the rig later."""
    try:
        return tuple(int(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise ValueError(f"--held-out must be comma-separated integers, not {text!r}") from None


def _add_render_args(p: argparse.ArgumentParser) -> None:
    """What the simulated digitizer renders (simulated labs only)."""
    p.add_argument("--scene", help=f"simulated lab: what is on the turntable (default duck): {', '.join(SCENE_NAMES)}")
    p.add_argument("--rig", help="rig TOML (default configs/rig.toml)")
    p.add_argument("--rows", type=int, help=f"image rows, >= {MIN_ROWS} and within the machine's memory "
                   "(docs/acquisition.md, Image size; default: the rig's)")
    p.add_argument("--cols", type=int, help=f"image columns, >= {MIN_COLS} and within the machine's memory "
                   "(default: the rig's)")
    p.add_argument("--seed", type=int, help="simulated lab: random seed of renders and sensor noise, >= 0 (default 0)")
    p.add_argument("--spp", type=int, help="simulated lab: indirect paths per pixel, >= 1 (default 16)")
    p.add_argument("--bounces", type=int, help="simulated lab: reflections after the first, >= 0 (default 3)")
    p.add_argument("--noise", choices=("none", "default"), help="simulated lab: sensor noise model (default default)")
    p.add_argument("--range-noise", type=float, help="simulated lab: sd in metres of Gaussian range noise along each "
                   "ray, >= 0 (default: the lab's [sim] range_noise)")


def add_scan_parser(sub: argparse._SubParsersAction) -> None:
    """`refscan scan`."""
    p = sub.add_parser("scan", help="acquire a session in the lab: range scan, plan, a capture per planned lamp",
                       description="Acquire a session (docs/acquisition.md). A simulated lab TOML starts the "
                                   "simulated devices in this process; a real one connects to its ports.")
    p.add_argument("session", nargs="?", help="session directory (same as --out; typical with --resume)")
    p.add_argument("--lab", help="lab TOML (default configs/lab-sim.toml; on --resume the recorded one)")
    p.add_argument("--out", help="session directory to create")
    p.add_argument("--resume", action="store_true",
                   help="finish an interrupted session (its session.toml is required): captures only what is not "
                        "stored and verified; a damaged capture is set aside (.damaged-<UTC>) and captured again")
    p.add_argument("--object", help="name of the scanned object (default: the scene's name)")
    p.add_argument("--held-out", help="extra lamps captured for checking, not for estimation (comma list)")
    p.add_argument("--config", help="estimation TOML whose [planner] plans the lamps (default configs/estimation.toml)")
    add_provenance_args(p)
    _add_render_args(p)


def add_provenance_args(p: argparse.ArgumentParser) -> None:
    """Who records a new session and why (recorded in session.toml's [session] with the session's unique id)."""
    p.add_argument("--operator", help="who runs the session (recorded; on --resume, logged as who resumed it)")
    p.add_argument("--notes", help="free-text notes on the session (recorded when it is created)")


def add_sim_lab_parser(sub: argparse._SubParsersAction) -> None:
    """`refscan sim-lab`."""
    p = sub.add_parser("sim-lab", help="run the simulated digitizer and relay board until Ctrl-C")
    p.add_argument("--config", default=str(configs_dir() / "lab-sim.toml"), help="lab TOML (default %(default)s)")
    _add_render_args(p)


def _out(a: argparse.Namespace) -> Path:
    """The session directory from --out or the positional argument."""
    if a.out and a.session and Path(a.out) != Path(a.session):
        raise ValueError(f"two session directories given: {a.session} and --out {a.out}")
    where = a.out or a.session
    if not where:
        raise ValueError("say where the session goes: --out DIR (or --resume DIR)")
    return Path(where)


def cmd_scan(a: argparse.Namespace) -> int:
    """refscan scan: 0 done, 1 a device or step failed (lamps off; --resume continues), 2 bad input."""
    request = scan.ScanRequest(
        out=_out(a), lab=a.lab, resume=a.resume, scene=a.scene, object_name=a.object, rig=a.rig, rows=a.rows,
        cols=a.cols, seed=a.seed, spp=a.spp, bounces=a.bounces, noise=a.noise, range_noise=a.range_noise,
        held_out=lamp_list(a.held_out) if a.held_out is not None else None, planner_config=a.config,
        operator=a.operator, notes=a.notes)
    setup = scan.prepare(request)
    try:
        with interrupts():
            session, result = scan.run(setup, ProgressView())
    except AcquisitionError as exc:
        print(f"refscan: scan failed: {exc}", file=sys.stderr)
        _report_lamps(exc.lamps, setup.out)
        return EXIT_DEVICE
    except Interrupted as exc:
        print(f"refscan: scan interrupted ({exc.signal_name})", file=sys.stderr)
        _report_lamps(exc.lamps, setup.out)
        return exc.exit_code
    print(scan.format_summary(session, result))
    _report_lamps(result.lamps, None)
    return 0


def _report_lamps(lamps: LampReadback | None, resume: Path | None) -> None:
    """What the final read-back of the lamp bank found, on stderr (then how to continue, if it stopped)."""
    if lamps is None:
        lamps = LampReadback.unknown("the lamp bank", "it was not reached")
    print(f"refscan: {lamps.summary()}", file=sys.stderr)
    if resume is not None:
        print(f"refscan: {scan.next_step(resume)}", file=sys.stderr)


def cmd_sim_lab(a: argparse.Namespace) -> int:
    """refscan sim-lab: the simulated lab with a scene on its turntable, until Ctrl-C."""
    spec = load_lab(a.config)
    range_sd = a.range_noise if a.range_noise is not None or spec.sim is None else spec.sim.range_noise
    options = scan.sim_options(a.spp, a.bounces, a.noise, a.seed, range_sd)
    turntable = SimTurntable(a.scene or scan.DEFAULT_SCENE, rig_for(a.rig, a.rows, a.cols), options)
    print(f"turntable: {turntable.scene} at {turntable.rig.n_rows}x{turntable.rig.n_cols}", flush=True)
    return run_sim_lab(spec, turntable)
