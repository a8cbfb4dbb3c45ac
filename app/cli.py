"""The `refscan` command line."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from app import bench
from app.config import rig_for
from app.progress import ProgressBar
from app.session import Session
from app.simulate import SimOptions, parse_lamps, simulate_session
from sim.scenes import SCENE_NAMES


class UsageError(ValueError):
    """A mistake in what the user asked for."""


def _add_sim_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rig", help="rig TOML (default configs/rig.toml)")
    p.add_argument("--rows", type=int, help="image rows (default: the rig's)")
    p.add_argument("--cols", type=int, help="image columns (default: the rig's)")
    p.add_argument("--spp", type=int, default=16, help="indirect paths per pixel (default 16)")
    p.add_argument("--bounces", type=int, default=3, help="reflections after the first; 0 = direct only")
    p.add_argument("--noise", choices=("none", "default"), default="default", help="sensor noise model")
    p.add_argument("--seed", type=int, default=0)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every sub-command."""
    ap = argparse.ArgumentParser(prog="refscan", description="Digitise how real objects reflect light.")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("simulate", help="render a built-in scene into a new session (with truth.exr)")
    p.add_argument("--scene", required=True, help=f"one of: {', '.join(SCENE_NAMES)}")
    p.add_argument("--lamps", default="all", help="'all' or a comma list such as 0,5,11")
    p.add_argument("--held-out", default="", help="extra lamps captured but not used for estimation")
    p.add_argument("--out", required=True, help="new session directory")
    _add_sim_args(p)

    p = sub.add_parser("info", help="print what a recorded session holds")
    p.add_argument("session")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("demo", help="run the main job on the simulated default")
    p.add_argument("--out", help="where to write the demo session (default: a new folder under ./refscan-demo)")

    p = sub.add_parser("bench", help="measure speed (and errors) on this machine")
    p.add_argument("--sim", action="store_true", help="the forward simulator")
    p.add_argument("--json", action="store_true", help="one JSON document")
    p.add_argument("--repeat", type=int, default=3, help="runs per figure; medians are reported")
    return ap


def cmd_simulate(a: argparse.Namespace) -> int:
    """refscan simulate."""
    if a.scene not in SCENE_NAMES:
        raise UsageError(f"unknown scene {a.scene!r}; choose one of: {', '.join(SCENE_NAMES)}")
    rig = rig_for(a.rig, a.rows, a.cols)
    lamps = parse_lamps(a.lamps, rig.n_lamps)
    held = parse_lamps(a.held_out, rig.n_lamps) if a.held_out.strip() else []
    opts = SimOptions(spp=a.spp, bounces=a.bounces, noise=a.noise, seed=a.seed)
    total = len(lamps) + len([p for p in held if p not in lamps])
    with ProgressBar(total, f"simulate {a.scene}") as bar:
        session = simulate_session(a.out, a.scene, lamps, rig, opts, held,
                                   progress=lambda k, n, lamp: bar.update(k, f"lamp {lamp}"))
    print(f"wrote session {session.path} ({rig.n_rows}x{rig.n_cols}, {total} captures)")
    return 0


def format_info(info: dict) -> str:
    """Session summary lines."""
    rows = [
        ("session", info["path"]), ("object", info["object"]), ("created", info["created"]),
        ("software", f"refscan {info['software_version']} (format {info['format_version']})"),
        ("size", "x".join(map(str, info["size"]))),
        ("scene", info["scene"] or "-"),
        ("range", "yes" if info["range"] else "missing"),
        ("planned", ",".join(map(str, info["planned"])) or "-"),
        ("captured", f"{len(info['captured'])}: " + (",".join(map(str, info["captured"])) or "-")),
        ("held out", ",".join(map(str, info["held_out"])) or "-"),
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


def cmd_demo(a: argparse.Namespace) -> int:
    """refscan demo: today a small simulated session of the duck, summarised."""
    out = Path(a.out) if a.out else Path("refscan-demo") / time.strftime("%Y%m%d-%H%M%S")
    rig = rig_for(None, 96, 96)
    lamps = [17, 29, 42, 6, 53]
    opts = SimOptions(spp=8, bounces=2, noise="default", seed=1)
    with ProgressBar(len(lamps), "demo: simulate duck") as bar:
        session = simulate_session(out, "duck", lamps, rig, opts,
                                   progress=lambda k, n, lamp: bar.update(k, f"lamp {lamp}"))
    print(format_info(Session.open(session.path).info()))
    return 0


def cmd_bench(a: argparse.Namespace) -> int:
    """refscan bench."""
    result: dict = {"machine": bench.machine()}
    parts = [a.sim] if any([a.sim]) else [True]
    if parts and (a.sim or not any([a.sim])):
        result["sim"] = bench.bench_sim(rig_for(None), repeat=a.repeat)
        if not a.json:
            print(bench.format_sim(result["sim"]))
    result["peak_rss_mb"] = round(bench.peak_rss_mb(), 1)
    print(json.dumps(result, indent=2) if a.json else f"peak memory: {result['peak_rss_mb']:.0f} MB")
    return 0


COMMANDS = {"simulate": cmd_simulate, "info": cmd_info, "demo": cmd_demo, "bench": cmd_bench}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: run a sub-command; user mistakes print one line to stderr and exit 2."""
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except KeyboardInterrupt:
        print("refscan: interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError) as e:
        if os.environ.get("REFSCAN_DEBUG"):
            raise
        print(f"refscan: error: {str(e).splitlines()[0] if str(e) else type(e).__name__}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
