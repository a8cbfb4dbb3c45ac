"""Method I in the pipeline: local Torrance-Sparrow fit, fill, direct re-rendering."""

from __future__ import annotations

import time

import numpy as np

from app.methods.events import Emitter, silent
from app.methods.prepared import MethodOutput, Prepared, at_points, fill_and_flag, fill_function
from app.methods.savings import specular_fit_seconds
from estimation.core.rerender import render_direct
from estimation.local import LocalConfig, estimate_local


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
                                res.notes, cfg.window, cfg.sigma_default)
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
