"""`refscan bench --geometry`: the direct model of eq. 1 at the true parameters on the surface refscan derives from the
range scan, against the simulator's direct render of the true surface (how much error the surface alone brings)."""

from __future__ import annotations

import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.methods.prepared import Prepared, prepare
from app.session.store import Session
from estimation.core.rerender import render_direct
from estimation.core.rig import RigConfig
from sim.render import Renderer, RenderSettings
from sim.scenes import SCENE_NAMES, get_scene
from sim.sensor import expose, range_noise

# The figures are at 128x128; four lamps spread over the lamp grid (bottom centre, centre, the -e_t
# corner of the upper row, top centre) light every side of a surface point that faces the camera.
GEOMETRY_SIZE = 128
GEOMETRY_LAMPS = (5, 29, 47, 54)
TOLERANCES = (0.005, 0.01, 0.02)   # relative errors whose shares are reported (0.5 %, 1 %, 2 %)
WORST = 8                          # worst (lamp, pixel) pairs listed
RANGE_NOISE_SEED = 1               # the seed of the range noise (--geometry-range-noise)


@dataclass(frozen=True)
class GeometryCheck:
    """The direct model at truth against the simulator's direct render on one scene (per lit (lamp, pixel) pair)."""

    scene: str
    size: str
    lamps: tuple[int, ...]
    surface_points: int          # pixels with a point and a normal in refscan's surface
    lit: int                     # (lamp, point) pairs the simulator or the model lights (direct radiance > 0)
    lit_without_point: int       # lit pairs at pixels where refscan's surface has no point
    model_only: int              # pairs the model lights but the simulator does not (shadow or facing disagrees)
    within: dict[str, float]     # share of the lit pairs with relative error <= each of TOLERANCES
    rel_median: float
    rel_p90: float
    rel_max: float
    worst: tuple[dict, ...]      # {"lamp", "row", "col", "rel", "simulated", "model"}, worst first
    normal_error_deg: dict[str, float]   # range-derived normal vs the simulator's true normal: median, p90, p99, max
    normal_error_interior_deg: dict[str, float]   # the same over points away from depth edges (obs.interior)
    seconds: float

    def to_json(self) -> dict:
        """The JSON object of `refscan bench --geometry --json` for this scene (keys: docs/simulator.md)."""
        return {"size": self.size, "lamps": list(self.lamps), "surface_points": self.surface_points, "lit": self.lit,
                "lit_without_point": self.lit_without_point, "model_only": self.model_only,
                "within": self.within, "rel_median": self.rel_median, "rel_p90": self.rel_p90,
                "rel_max": self.rel_max, "worst": list(self.worst), "normal_error_deg": self.normal_error_deg,
                "normal_error_interior_deg": self.normal_error_interior_deg, "seconds": self.seconds}


def relative_error(model: np.ndarray, simulated: np.ndarray) -> np.ndarray:
    """max over RGB of |model - simulated| / simulated [...]; a channel the simulator leaves dark counts 1 if lit."""
    s = np.asarray(simulated, np.float64)
    m = np.asarray(model, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(s > 0, np.abs(m - s) / np.where(s > 0, s, 1.0), np.where(m > 0, 1.0, 0.0))
    return rel.max(axis=-1)


def _tolerance_key(tol: float) -> str:
    """0.005 -> '0.5%', the key of a tolerance in `within`."""
    return f"{100 * tol:g}%"


def normal_error_deg(estimated: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Angle in degrees between unit normals [..., 3] (atan2 of |a x b| and a.b, accurate at small angles)."""
    cross = np.linalg.norm(np.cross(estimated, true), axis=-1)
    return np.degrees(np.arctan2(cross, np.einsum("...k,...k", estimated, true)))


def _angle_stats(ang: np.ndarray) -> dict[str, float]:
    """Median, 90th, 99th percentile and max of the finite angles (degrees); zeros when there are none."""
    ang = ang[np.isfinite(ang)]
    return {k: round(float(np.percentile(ang, q)), 4) if ang.size else 0.0
            for k, q in (("median", 50), ("p90", 90), ("p99", 99), ("max", 100))}


def _session_of(renderer: Renderer, path: Path, lamps: Sequence[int], noise_sd: float = 0.0
                ) -> tuple[Session, np.ndarray]:
    """A session of the scene as `refscan simulate` writes it (float32 range with noise_sd metres of Gaussian range
    noise, seed RANGE_NOISE_SEED; truth) with the noise-free direct renders as its captures; returns it and the
    renders' radiance [P, R*C, 3]."""
    rig = renderer.rig
    session = Session.create(path, rig, renderer.scene.name, scene=renderer.scene.name, seed=0)
    rng = np.random.default_rng(RANGE_NOISE_SEED) if noise_sd > 0 else None
    session.write_range(range_noise(renderer.range_image(), noise_sd, rng))
    session.write_truth(*renderer.truth())
    session.set_plan(list(lamps))
    radiance = []
    for lamp in lamps:
        rad = renderer.capture([lamp], RenderSettings(bounces=0))
        session.write_capture(lamp, expose(rad, rig.sensor, None), spp=1, bounces=0, noise="none")
        radiance.append(rad.reshape(-1, 3))
    return session, np.stack(radiance)


def _model_at_truth(prep: Prepared, renderer: Renderer) -> np.ndarray:
    """Eq. 1 at the true parameters on the prepared surface, every observed lamp [P, N, 3] (render_direct)."""
    n = prep.surface.size
    rho_d, rho_s, sigma = renderer.truth()
    px = prep.obs.pixels
    return render_direct(prep.obs, rho_d.reshape(n, 3)[px], rho_s.reshape(n, 3)[px], sigma.reshape(n)[px])


def check_scene(name: str, rig: RigConfig, *, lamps: Sequence[int] = GEOMETRY_LAMPS, worst: int = WORST,
                range_noise_sd: float = 0.0) -> GeometryCheck:
    """Simulate the scene on `rig` (range_noise_sd metres of Gaussian noise on its range scan), prepare it as the
    methods do (app/methods/prepared.py) and compare the direct model at truth with the simulator's direct render
    (bounces 0, no sensor noise, the exact surface) at every lit (lamp, pixel)."""
    t0 = time.perf_counter()
    renderer = Renderer(get_scene(name), rig)
    lamps = tuple(int(p) for p in lamps)
    with tempfile.TemporaryDirectory(prefix="refscan-geometry-") as tmp:
        session, radiance = _session_of(renderer, Path(tmp) / "session", lamps, range_noise_sd)
        prep = prepare(session, prune=True, lamps=list(lamps))
    rows = [lamps.index(int(p)) for p in prep.obs.lamps]
    sim_all = radiance[rows]                                   # [P, R*C, 3]
    px = prep.obs.pixels
    sim = sim_all[:, px]
    model = _model_at_truth(prep, renderer)
    lit = (sim > 0).any(-1) | (model > 0).any(-1)   # a pair either side lights; the other side dark counts 100 %
    on_point = np.zeros(sim_all.shape[:2], bool)
    on_point[:, px] = True
    rel = relative_error(model, sim)
    rel_lit = rel[lit]
    order = np.argsort(rel_lit)[::-1][:worst]
    p_idx, n_idx = np.nonzero(lit)
    worst_rows = tuple({"lamp": int(prep.obs.lamps[p_idx[k]]), "row": int(px[n_idx[k]] // rig.n_cols),
                        "col": int(px[n_idx[k]] % rig.n_cols), "rel": round(float(rel_lit[k]), 5),
                        "simulated": round(float(sim[p_idx[k], n_idx[k]].sum()), 6),
                        "model": round(float(model[p_idx[k], n_idx[k]].sum()), 6)} for k in order)
    true_n = renderer.true_normals().reshape(-1, 3)[px]
    ang = normal_error_deg(prep.obs.normals, true_n)
    share = {_tolerance_key(t): round(float((rel_lit <= t).mean()), 5) if rel_lit.size else 0.0 for t in TOLERANCES}
    stat = (lambda q: round(float(np.percentile(rel_lit, q)), 6)) if rel_lit.size else (lambda q: 0.0)
    return GeometryCheck(
        scene=name, size=f"{rig.n_rows}x{rig.n_cols}", lamps=tuple(int(p) for p in prep.obs.lamps),
        surface_points=int(len(px)), lit=int(lit.sum()),
        lit_without_point=int(((sim_all > 0).any(-1) & ~on_point).sum()),
        model_only=int(((model > 0).any(-1) & ~(sim > 0).any(-1)).sum()), within=share,
        rel_median=stat(50), rel_p90=stat(90), rel_max=stat(100), worst=worst_rows,
        normal_error_deg=_angle_stats(ang), normal_error_interior_deg=_angle_stats(ang[prep.obs.interior]),
        seconds=round(time.perf_counter() - t0, 3))


def bench_geometry(rig: RigConfig, scenes: Sequence[str] | None = None, size: int = GEOMETRY_SIZE,
                   lamps: Sequence[int] = GEOMETRY_LAMPS, range_noise_sd: float = 0.0) -> dict:
    """The direct-model check on each scene (default every built-in scene) at size x size, with range_noise_sd
    metres of range noise."""
    rig = rig.with_size(size, size)
    return {"size": f"{size}x{size}", "lamps": list(lamps), "tolerances": [_tolerance_key(t) for t in TOLERANCES],
            "range_noise": float(range_noise_sd),
            "scenes": {name: check_scene(name, rig, lamps=lamps, range_noise_sd=range_noise_sd).to_json()
                       for name in scenes or SCENE_NAMES}}


def format_geometry(result: dict) -> str:
    """A table per scene: shares within each tolerance, error percentiles, normal errors, the worst pixels."""
    keys = result["tolerances"]
    noise = result.get("range_noise", 0.0)
    lines = [f"direct model at truth on refscan's surface vs the simulator's direct render, {result['size']}, "
             f"lamps {','.join(map(str, result['lamps']))}" + (f", range noise {1e3 * noise:g} mm" if noise else ""),
             f"  {'scene':<13} {'lit':>7} " + " ".join(f"{'<=' + k:>7}" for k in keys)
             + f" {'median':>8} {'p90':>8} {'max':>7}  normal err deg (median/p90/p99)"]
    for name, r in result["scenes"].items():
        ne = r["normal_error_deg"]
        lines.append(f"  {name:<13} {r['lit']:>7} " + " ".join(f"{100 * r['within'][k]:>6.2f}%" for k in keys)
                     + f" {100 * r['rel_median']:>7.3f}% {100 * r['rel_p90']:>7.2f}% {100 * r['rel_max']:>6.0f}%"
                     f"  {ne['median']:.3f}/{ne['p90']:.2f}/{ne['p99']:.1f}")
    lines.append("  worst pixels (lamp row,col rel):")
    for name, r in result["scenes"].items():
        lines.append(f"  {name:<13} " + "; ".join(f"{w['lamp']} {w['row']},{w['col']} {100 * w['rel']:.0f}%"
                                                   for w in r["worst"][:4]))
    return "\n".join(lines)
