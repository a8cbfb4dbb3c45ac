"""Method I in the pipeline: local Torrance-Sparrow fit, fill, direct re-rendering."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from app.prepared import MethodOutput, Prepared, at_points, fill_and_flag, state_map, to_maps
from estimation.fill import fill
from estimation.local import LocalConfig, estimate_local
from estimation.rerender import render_direct


def run_local(prep: Prepared, cfg: LocalConfig, say: Callable[[str], None] = lambda _m: None) -> MethodOutput:
    """Method I with fill (3.2); the captures are re-rendered with direct light only."""
    wall = {}
    t0 = time.perf_counter()

    def fill_points(rho_d: np.ndarray, state: np.ndarray) -> np.ndarray:
        filled, _ = fill(to_maps(prep, rho_d), state_map(prep, state), prep.surface, cfg.window, 0.0)
        return filled.reshape(-1, 3)[prep.obs.pixels]

    res = estimate_local(prep.obs, prep.images, prep.session.rig.sensor, cfg, fill_points)
    wall["local"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    maps, flags = fill_and_flag(prep, res.rho_d, res.rho_s, res.sigma, res.diffuse_state, res.specular_state,
                                res.notes, cfg.window, cfg.sigma_default)
    wall["fill"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    predicted = render_direct(prep.obs, *at_points(prep, maps))
    wall["rerender"] = time.perf_counter() - t0
    return MethodOutput(maps, flags, predicted, wall, {"variant": cfg.variant})
