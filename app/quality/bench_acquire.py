"""`refscan bench --acquire`: what an acquisition costs over the simulated lab on loopback, besides the scans.

Two figures, medians of `repeat` runs:
- session: a 12-lamp session of the duck at 128x128 exactly as `refscan scan` runs it (configs/lab-sim.toml as
  shipped, full render), wall time from starting the lab to the last lamp off, and per lamp the time inside
  Digitizer.scan (turn, render, drop-folder wait) versus everything else (switching with read-back, the
  post-scan read-back, reading and checking the image, the atomic store with its sha256, the log lines);
- floor: the same session with a 0.01 s turn and a constant image, so each lamp's whole step is overhead
  (the driver's wait and EXR check and the simulator's EXR write included): an upper bound on the overhead.
"""

from __future__ import annotations

import dataclasses
import statistics
import tempfile
import time
from pathlib import Path
from types import MappingProxyType

import numpy as np

from app.acquisition import scan
from app.acquisition.devices import LabDevices, load_lab
from app.acquisition.planning import load_planner_config
from app.acquisition.run import AcquisitionResult, acquire
from app.acquisition.turntable import SimTurntable
from app.configs import configs_dir, rig_for
from app.session.store import Session
from sim.lab import SimLab

SCENE, SIZE, LAMPS = "duck", 128, 12
FLOOR_TURN = MappingProxyType({"scan_seconds": 0.01, "progress_steps": 1})


def _median(values: list[float]) -> float:
    """Median rounded for the report."""
    return round(statistics.median(values), 4)


def _session_run(out: Path, seed: int) -> tuple[float, AcquisitionResult]:
    """One `refscan scan` of the duck at 128x128 with the plan capped at LAMPS lamps."""
    setup = scan.prepare(scan.ScanRequest(out=out, scene=SCENE, rows=SIZE, cols=SIZE, seed=seed))
    setup = dataclasses.replace(setup, planner=dataclasses.replace(setup.planner, max_lamps=LAMPS))
    t0 = time.perf_counter()
    _, result = scan.run(setup)
    return time.perf_counter() - t0, result


def _floor_run(out: Path, turntable: SimTurntable) -> tuple[float, AcquisitionResult]:
    """The same session with a near-instant turn and a constant texture image."""
    spec = load_lab(configs_dir() / scan.DEFAULT_LAB)
    assert spec.sim is not None
    shape = (turntable.rig.n_rows, turntable.rig.n_cols, 3)
    flat = np.ones(shape, np.float32)
    sim = dataclasses.replace(spec.sim, **FLOOR_TURN)
    planner = dataclasses.replace(load_planner_config(), max_lamps=LAMPS)
    t0 = time.perf_counter()
    with SimLab(sim, turntable.range_image, lambda lamps: flat) as lab, \
            LabDevices.connect(spec.devices.with_endpoints(**lab.endpoints())) as devices:
        session = Session.create(out, turntable.rig, SCENE, scene=SCENE, seed=0)
        result = acquire(session, devices, spec.acquisition, planner=planner)
    return time.perf_counter() - t0, result


def _summary(runs: list[tuple[float, AcquisitionResult]]) -> dict:
    """Medians over runs (wall) and over every lamp of every run (per-lamp parts)."""
    timings = [t for _, r in runs for t in r.timings]
    return {"lamps": len(runs[0][1].captured), "wall_s_median": _median([w for w, _ in runs]),
            "wall_s_all": [round(w, 2) for w, _ in runs],
            "per_lamp_s_median": _median([t.total_s for t in timings]),
            "scan_s_median": _median([t.scan_s for t in timings]),
            "overhead_s_median": _median([t.overhead_s for t in timings]),
            "overhead_s_max": round(max(t.overhead_s for t in timings), 4)}


def bench_acquire(repeat: int = 3) -> dict:
    """Both figures (see the module docstring), medians of `repeat` runs each."""
    render = scan.sim_options(None, None, None, 0)
    turntable = SimTurntable(SCENE, rig_for(None, SIZE, SIZE), render)
    with tempfile.TemporaryDirectory(prefix="refscan-bench-acquire-") as tmp:
        sessions = [_session_run(Path(tmp) / f"session-{k}", 0) for k in range(max(1, repeat))]
        floors = [_floor_run(Path(tmp) / f"floor-{k}", turntable) for k in range(max(1, repeat))]
    spec = load_lab(configs_dir() / scan.DEFAULT_LAB)
    assert spec.sim is not None
    return {"scene": SCENE, "size": f"{SIZE}x{SIZE}", "repeat": max(1, repeat),
            "turn_s": spec.sim.scan_seconds, "spp": render.spp, "bounces": render.bounces,
            "session": _summary(sessions), "floor": {**_summary(floors), "turn_s": FLOOR_TURN["scan_seconds"]}}


def format_acquire(result: dict) -> str:
    """Human-readable lines for bench_acquire's result."""
    s, f = result["session"], result["floor"]
    return "\n".join([
        f"acquisition: {result['scene']} {result['size']}, {s['lamps']} lamps over the simulated lab on loopback, "
        f"median of {result['repeat']}",
        f"  session ({result['turn_s']:g} s turn, {result['spp']} spp, {result['bounces']} bounces): "
        f"{s['wall_s_median']:.1f} s wall; per lamp {s['per_lamp_s_median']:.3f} s = scan {s['scan_s_median']:.3f} s"
        f" + overhead {s['overhead_s_median']:.3f} s (max {s['overhead_s_max']:.3f} s)",
        f"  floor ({f['turn_s']:g} s turn, constant image): {f['wall_s_median']:.1f} s wall; whole step per lamp "
        f"{f['per_lamp_s_median']:.3f} s, of which outside the scan call {f['overhead_s_median']:.3f} s",
    ])
