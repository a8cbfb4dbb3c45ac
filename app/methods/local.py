"""Method I in the pipeline: local Torrance-Sparrow fit, fill, direct re-rendering."""

from __future__ import annotations

import time

import numpy as np

from app.methods.events import Emitter, silent
from app.methods.prepared import MethodOutput, OwnRhoD, Prepared, at_points, fill_and_flag, fill_function
from app.methods.savings import specular_fit_seconds
from estimation.core.observe import select_points
from estimation.core.rerender import render_direct
from estimation.core.states import NOTE_MISFIT
from estimation.local import RHO_D_SLACK, LocalConfig, diffuse_given_lobe, estimate_local


def run_local(prep: Prepared, cfg: LocalConfig, events: Emitter | None = None) -> MethodOutput:
    """Method I with fill (3.2); the captures are re-rendered with direct light only (cancellable between them)."""
    events = events or silent()
    wall = {}
    t0 = time.perf_counter()

    points = specular_points(prep, cfg)
    res = estimate_local(prep.obs, prep.images, prep.session.rig.sensor, cfg, fill_function(prep, cfg.window),
                         specular=points)
    wall["local"] = time.perf_counter() - t0
    skipped = []
    if points is not None:
        rule = ("has 2 usable T_both observations (eq. 7 needs two)" if cfg.variant == "paper" else
                "has a usable T_both observation or one where the largest lobe the object may have "
                "([planner.model] rho_s_max, sigma_max) rises above the sensor noise")
        skipped.append({"stage": "specular fit",
                        "why": f"nothing is specular-measurable: no point {rule}; rho_s = 0 everywhere and every "
                        "specular state is not estimable (rho_d from the diffuse-only model)",
                        "saved_s": round(specular_fit_seconds(prep.obs, prep.images, prep.session.rig.sensor,
                                                              cfg, ~points), 4),
                        "saved_how": "timed sample: the full and the diffuse-only fit on 5% of the points, scaled up"})
    events.check()
    t0 = time.perf_counter()
    maps, flags = fill_and_flag(prep, res.rho_d, res.rho_s, res.sigma, res.diffuse_state, res.specular_state,
                                res.notes, cfg.window, cfg.sigma_default,
                                own_rho_d=None if cfg.variant == "paper" else own_rho_d_function(prep, cfg),
                                materials=None if cfg.variant == "paper" else cfg.materials)
    wall["fill"] = time.perf_counter() - t0
    events.check()
    t0 = time.perf_counter()
    predicted = render_direct(prep.obs, *at_points(prep, maps))
    wall["rerender"] = time.perf_counter() - t0
    return MethodOutput(maps, flags, predicted, wall, {"variant": cfg.variant, "skipped": skipped})


def specular_points(prep: Prepared, cfg: LocalConfig) -> np.ndarray | None:
    """All-False [N] when no point is specular-measurable (the specular fit is left out), else None: fit it.

    A per-point restriction would save little (the fit is vectorised) and drop the full fit's checks at points
    where a lobe-like residual marks a misfit; so the stage is left out only when nothing is measurable.
    """
    if not prep.prune or prep.analysis is None:
        return None
    a = prep.analysis
    points = (a.specular_measurable(min_tboth=2) if cfg.variant == "paper"
              else a.specular_measurable(min_tboth=1, use_signal=True))
    return None if points.any() else points


def own_rho_d_function(prep: Prepared, cfg: LocalConfig, indirect: np.ndarray | None = None) -> OwnRhoD:
    """Method I's rho_d of given points from their own observations with a lobe held fixed (diffuse_given_lobe),
    wherever a point has a usable observation; flagged NOTE_MISFIT where the fit leaves a reduced chi^2 above
    max_reduced_chi2 or an albedo above 1 (RIG.md: light the direct model cannot explain, as the joint fit
    flags it). indirect [P, N, 3]: method II's interreflected irradiance at the observations."""
    sensor = prep.session.rig.sensor

    def own(points: np.ndarray, rho_s: np.ndarray, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        sub = select_points(prep.obs, points)
        rho_d, reduced, n_obs = diffuse_given_lobe(sub, prep.images[:, points], sensor, cfg, rho_s, sigma,
                                                   indirect=None if indirect is None else indirect[:, points])
        misfit = (np.isfinite(reduced) & (reduced > cfg.max_reduced_chi2)) | (rho_d.max(axis=1) > 1.0 + RHO_D_SLACK)
        return rho_d, n_obs >= 1, np.where(misfit, NOTE_MISFIT, 0)
    return own

