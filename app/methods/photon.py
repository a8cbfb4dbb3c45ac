"""Method III in the pipeline: inverse photon mapping (seed paper section 5) from method II's or I's estimate.

The photon paths and the gather are traced once per run (estimation/photon/forward.py); the iterations only re-weight
them. The report carries the error and elapsed time after every iteration (the paper's Fig. 24), what was
traced, and which points were flagged. A surface on which no point sees another has no interreflection: the
photon work is skipped, the report says so, and the result is the initial method's.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from app.methods.events import Emitter, Stage
from app.methods.prepared import MethodOutput, Prepared, at_points, captured_radiance, fill_and_flag, gap_test
from estimation.core.metrics import image_error
from estimation.core.rerender import render_direct
from estimation.core.states import ESTIMATED, NOTE_DIVERGED, diffuse_state, specular_state
from estimation.core.surface import GridMesh, range_to_mesh
from estimation.local import LocalConfig
from estimation.photon.forward import PhotonModel, build_photon_model
from estimation.photon.inverse import (
    PhotonConfig,
    PhotonResult,
    direct_terms,
    estimate_photon,
    predict,
    render_incoming,
    specular_in,
    starting_params,
)


def initial_method(cfg: PhotonConfig, available: list[str]) -> str:
    """The method whose estimate starts the iteration: photon.initial, 'auto' = radiosity when available."""
    if cfg.initial == "auto":
        return "radiosity" if "radiosity" in available else "local"
    if cfg.initial not in available:
        raise ValueError(f"photon.initial = {cfg.initial!r}, but method {cfg.initial} is not available "
                         f"(available: {', '.join(available)})")
    return cfg.initial


def point_states(prep: Prepared, flags: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The initial method's diffuse and specular states and note bits at the surface points (fills count as not
    estimated, so they are filled again from the refined neighbours)."""
    f = flags.reshape(-1)[prep.obs.pixels]
    d = np.where(diffuse_state(f) == ESTIMATED, ESTIMATED, 4).astype(np.uint32)
    s = np.where(specular_state(f) == ESTIMATED, ESTIMATED, 4).astype(np.uint32)
    return d, s, (f & np.uint32(0xFFFF0000)).astype(np.uint32)


def transport_mesh(prep: Prepared, cfg: PhotonConfig) -> GridMesh:
    """The surface the photons travel on: the range grid with photon.depth_jump (0: the rig's mesh), bridged
    where the surface runs on straight across a larger step (straight_jump, straight_turn_deg; 0: not)."""
    rig = prep.session.rig
    straight = (cfg.straight_jump, cfg.straight_turn_deg) if cfg.straight_turn_deg > 0 else None
    if straight is None and (cfg.depth_jump == 0 or cfg.depth_jump == rig.depth_jump):
        return prep.mesh
    return range_to_mesh(prep.range_image, rig, depth_jump=cfg.depth_jump or rig.depth_jump, straight=straight)


def photon_model(prep: Prepared, cfg: PhotonConfig, proposal: tuple[np.ndarray, np.ndarray, np.ndarray]
                 ) -> PhotonModel:
    """Trace and gather the photons of the session's captured lamps on its grid mesh (once per run)."""
    rig, obs = prep.session.rig, prep.obs
    gains = rig.intensity * rig.lamp_gains[obs.lamps]
    point_vertex = prep.mesh.pixel_vertex.reshape(-1)[obs.pixels]
    return build_photon_model(prep.mesh, point_vertex, obs.view, rig, obs.lamps, gains, proposal,
                              config=cfg.photon_map(rig.n_cols), gap_test=gap_test(prep),
                              transport=transport_mesh(prep, cfg))


def render_full(prep: Prepared, model: PhotonModel, params: tuple[np.ndarray, np.ndarray, np.ndarray]
                ) -> np.ndarray:
    """Every capture re-rendered with all interreflections (exact direct term + photon map), [P, N, 3]."""
    d, e_lamp = direct_terms(prep.obs)
    inc = render_incoming(model, params)
    pred = predict(prep.obs, d, e_lamp, inc.e, specular_in(model, inc, params[2]), params)
    return np.where((prep.obs.cos_v > 0)[None, :, None], pred, 0.0)


def skipped_output(init: MethodOutput, init_name: str, why: str, wall: dict[str, float],
                   extra: dict) -> MethodOutput:
    """The initial method's result reported as method III, with the skip."""
    report = {"initial": init_name, **extra, "skipped": [{"stage": "photon mapping", "why": why}],
              "interreflection_skipped": True, "iterations": []}
    return MethodOutput(init.maps, init.flags, init.predicted, {**wall}, report)


def run_photon(prep: Prepared, cfg: PhotonConfig, local: LocalConfig, done: dict[str, MethodOutput],
               events: Emitter, run_method: Callable[[str, Emitter], MethodOutput],
               available: list[str]) -> MethodOutput:
    """Method III: trace once, iterate (paper or joint), keep the best iterate per point, fill, re-render.

    run_method(name, emitter) runs an earlier method when its output is not in `done` (its time is reported
    apart). Its events: the initial method in the first 30% of its part of the run, tracing at 30%, iteration k
    of at most n at 40% + 50% k / n (one event per iteration, with its relative error).
    """
    wall: dict[str, float] = {}
    t_start = time.perf_counter()
    init_name = initial_method(cfg, available)
    init = done.get(init_name)
    if init is None:
        events.emit(Stage.INITIAL, f"photon: initial values from method {init_name}")
        init = run_method(init_name, events.part(0.0, 0.3, init_name))
        wall["initial"] = time.perf_counter() - t_start
    t_start = time.perf_counter()
    states = point_states(prep, init.flags)
    params0 = starting_params(at_points(prep, init.maps), states[1] == ESTIMATED, prep.obs.pixels,
                              prep.surface.shape, cfg)
    extra = {"variant": cfg.variant, "photons_per_lamp": cfg.photons}
    if prep.obs.shadows_skipped:
        return skipped_output(init, init_name, "the surface has no concave vertex, so no point sees another: no "
                              "photon traced, the result is the initial method's", wall, extra)
    events.emit(Stage.TRACING, f"photon: tracing {cfg.photons} photons per lamp for {len(prep.obs.lamps)} lamps",
                at=0.3)
    model = photon_model(prep, cfg, params0)
    wall.update({k: round(v, 4) for k, v in model.seconds.items()})
    if not model.interreflection:
        return skipped_output(init, init_name, f"none of the {cfg.open_rays} rays per point reached another part "
                              "of the surface: no interreflection, the result is the initial method's", wall, extra)
    t0 = time.perf_counter()
    res = estimate_photon(prep.obs, prep.images, prep.session.rig.sensor, model, params0,
                          states, cfg, local, prep.surface.shape, started=t_start,
                          on_iteration=lambda k, err, _t: iteration_event(events, cfg, k, err))
    wall["photon_iterations"] = time.perf_counter() - t0
    events.check()
    t0 = time.perf_counter()
    maps, flags = fill_and_flag(prep, res.rho_d, res.rho_s, res.sigma, res.diffuse_state, res.specular_state,
                                res.notes, local.window, local.sigma_default)
    keep_interpolated_lobes(prep, maps, res)
    wall["fill"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    predicted = render_full(prep, model, at_points(prep, maps))
    wall["rerender"] = time.perf_counter() - t0
    events.check()
    t0 = time.perf_counter()
    earlier = {k: render_full(prep, model, at_points(prep, v.maps)) for k, v in {**done, init_name: init}.items()
               if k != "photon"}
    table = table3(prep, {**earlier, "photon": predicted})
    wall["table3"] = time.perf_counter() - t0
    report = {**photon_report(cfg, init_name, model, res, extra), "table3": table}
    return MethodOutput(maps, flags, predicted, wall, report)


def iteration_event(events: Emitter, cfg: PhotonConfig, k: int, error: float) -> None:
    """The event of iteration k: its relative error, placed at 40% + 50% k / limit of method III's part."""
    events.emit(Stage.ITERATION, f"photon {cfg.variant} iteration {k}: relative error {error:.5f}",
                at=0.4 + 0.5 * k / cfg.iteration_limit, iteration=k, error=error)


TABLE3_RENDERER = ("every method's estimate rendered with all interreflections by method III's photon map (exact "
                   "direct term + the photons traced for this run, re-weighted by that estimate), as the paper's "
                   "Table 3")


def table3(prep: Prepared, rendered: dict[str, np.ndarray]) -> dict:
    """The paper's Table 3: image error (mean, variance, relative RMSE) of every method's captures [P, N, 3] as
    rendered by the same full-interreflection renderer (this run's photon model, render_full), same pixels."""
    captured, usable = captured_radiance(prep)
    out = {}
    for name, pred in rendered.items():
        err = image_error(captured, pred, usable)
        out[name] = {k: err[k] for k in ("mean", "variance", "relative_rmse")}
    return {"renderer": TABLE3_RENDERER, "methods": out}


def keep_interpolated_lobes(prep: Prepared, maps: dict[str, np.ndarray], res: PhotonResult) -> None:
    """Write the lobes the estimate used at points without a measured lobe (the paper's 5.4 row interpolation)
    over the 3.2 fill, so the maps re-render the glints they explain; the flags keep the fill states."""
    est = res.specular_state == ESTIMATED
    px = prep.obs.pixels[~est]
    maps["rho_s"].reshape(-1, 3)[px] = res.rho_s[~est]
    maps["sigma"].reshape(-1)[px] = res.sigma[~est]


def photon_report(cfg: PhotonConfig, init_name: str, model: PhotonModel, res: PhotonResult, extra: dict) -> dict:
    """Method III's own report fields: the iteration curve (Fig. 24), what was traced, what was flagged."""
    its = res.iterations
    if not its:
        best = 0
    elif cfg.variant == "joint":
        best = int(its[-1]["iteration"])      # the joint solver keeps its last iterate whole
    else:
        best = int(np.argmin([it["error"] for it in its]))     # the paper's rule (per point; this is the total's)
    paths = model.paths
    return {
        "initial": init_name, **extra,
        "iterations": its,
        "best_iteration": best,
        "iterations_run": len(its) - 1,
        "points_by_iteration": np.bincount(res.best_iteration, minlength=len(its)).tolist(),
        "photons": {"emitted": paths.emitted, "stored": len(paths), "rays": paths.rays,
                    "max_reflections": cfg.max_reflections, "column_bins": model.bins, "radius_m": cfg.radius,
                    "gather_entries": int(model.gather.kernel.nnz), "gather_points": model.gather.n_gather,
                    "by_reflection": np.bincount(paths.level, minlength=cfg.max_reflections + 1)[1:].tolist()},
        "interreflection": {"max_indirect_share": float(res.indirect_share.max(initial=0.0)),
                            "mean_indirect_share": float(res.indirect_share.mean()) if res.indirect_share.size
                            else 0.0,
                            "flagged_points": int(((res.notes & NOTE_DIVERGED) > 0).sum()),
                            "lobes_row_interpolated": int((res.specular_state != ESTIMATED).sum()),
                            "max_indirect_share_allowed": cfg.max_indirect_share},
        "interreflection_skipped": False,
        "flag_notes": {"NOTE_DIVERGED": NOTE_DIVERGED},
    }


def forward_photon(prep: Prepared, maps: dict[str, np.ndarray], cfg: PhotonConfig) -> np.ndarray:
    """Method III's forward model for `refscan report`: the lamps of prep re-rendered with all interreflections."""
    params = at_points(prep, maps)
    if prep.obs.shadows_skipped:
        return render_direct(prep.obs, *params)
    return render_full(prep, photon_model(prep, cfg, params), params)
