"""Method II in the pipeline: inverse radiosity (seed paper section 4), fill, re-rendering with interreflection.

The form factors are cached in results/radiosity/form_factors.npz (keyed by the mesh, the ray count and the
seed), so re-estimating a session does not cast them again. A surface without a concave vertex, or whose
form factors hold no mass, has no interreflection: the interreflection work is skipped, the report says so,
and the result is method I's.
"""

from __future__ import annotations

import time
import zipfile
from pathlib import Path

import numpy as np

from app.methods.events import Emitter, Stage, silent
from app.methods.local import own_rho_d_function, run_local
from app.methods.prepared import MethodOutput, Prepared, at_points, fill_and_flag, fill_function, gap_test
from app.session import atomic
from estimation.core.raycast import RayCaster
from estimation.core.rerender import render_direct
from estimation.core.states import NOTE_DIVERGED
from estimation.core.surface import GridMesh, range_to_mesh
from estimation.local import LocalConfig
from estimation.radiosity.formfactors import FormFactors, cache_key, form_factors, from_arrays, to_arrays
from estimation.radiosity.interreflection import (
    RadiosityScene,
    Rerendered,
    estimate_radiosity,
    observed_interreflection,
    radiosity_scene,
    rendered_interreflection,
)
from estimation.radiosity.patches import Patches, grid_patches
from estimation.radiosity.solve import RadiosityConfig

CACHE_NAME = "form_factors.npz"


def cache_path(prep: Prepared) -> Path:
    """Where a session keeps its form factors: results/radiosity/form_factors.npz."""
    return prep.session.results_dir("radiosity") / CACHE_NAME


def load_form_factors(path: Path, key: str) -> FormFactors | None:
    """The cached form factors at path if they carry this key (no pickle), else None."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            return from_arrays({k: z[k] for k in z.files}, key)
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None


def save_form_factors(path: Path, ff: FormFactors, key: str) -> None:
    """Write the form factors atomically (temp file + rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic.atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **to_arrays(ff, key))


def radiosity_mesh(prep: Prepared, cfg: RadiosityConfig) -> GridMesh:
    """The surface the form factors are cast on: the range grid with radiosity.depth_jump (0: the rig's mesh)."""
    if cfg.depth_jump == 0:
        return prep.mesh
    return range_to_mesh(prep.range_image, prep.session.rig, depth_jump=cfg.depth_jump)


def session_form_factors(prep: Prepared, mesh: GridMesh, patches: Patches, cfg: RadiosityConfig,
                         path: Path) -> tuple[FormFactors, bool, str | None]:
    """The form factors from the cache at path, or cast now (and cached); whether cached; why not stored.

    An unreadable or stale cache file is recomputed; one that cannot be written is reported, not fatal.
    """
    test = gap_test(prep)
    key = cache_key(mesh.vertices, mesh.faces, patches.face_patch, cfg.rays_per_patch, cfg.seed, cfg.gap_passes,
                    test.key())
    if cfg.cache:
        ff = load_form_factors(path, key)
        if ff is not None:
            return ff, True, None
    ff = form_factors(RayCaster(mesh.vertices, mesh.faces), patches.face_patch, patches.n, cfg.rays_per_patch,
                      cfg.seed, cfg.gap_passes, test)
    if cfg.cache:
        try:
            save_form_factors(path, ff, key)
        except OSError as e:
            return ff, False, f"form factors not cached: {str(e).splitlines()[0] if str(e) else type(e).__name__}"
    return ff, False, None


def scene_radiance(prep: Prepared, scene: RadiosityScene) -> np.ndarray:
    """Captured radiance [P, M, 3] at the radiosity scene's points (observed points and bridging vertices)."""
    gain = prep.session.rig.sensor.gain
    if len(scene.pixels) == len(prep.obs.pixels) and np.array_equal(scene.pixels, prep.obs.pixels):
        return np.asarray(prep.images, np.float64) / gain
    out = np.stack([prep.session.read_capture(int(p)).reshape(-1, 3)[scene.pixels] for p in prep.obs.lamps])
    out = out.astype(np.float64) / gain
    out[:, scene.of_obs] = np.asarray(prep.images, np.float64) / gain
    return out


def as_method_one(prep: Prepared, local_cfg: LocalConfig, done: dict[str, MethodOutput], why: str,
                  extra: dict, wall: dict[str, float], events: Emitter) -> MethodOutput:
    """Method I's result (reused if it already ran on this session), reported as method II with the skip."""
    base = done.get("local") or run_local(prep, local_cfg, events)
    report = {"variant": local_cfg.variant, **extra,
              "skipped": [{"stage": "interreflection", "why": why}], "interreflection_skipped": True}
    return MethodOutput(base.maps, base.flags, base.predicted, {**wall, **base.wall_s}, report)


def radiosity_setup(prep: Prepared, cfg: RadiosityConfig, events: Emitter, wall: dict[str, float]
                    ) -> tuple[GridMesh, Patches, FormFactors, bool, str | None]:
    """The radiosity mesh, its patches and their form factors (from the cache when it holds them)."""
    t0 = time.perf_counter()
    mesh = radiosity_mesh(prep, cfg)
    patches = grid_patches(mesh)
    wall["patches"] = time.perf_counter() - t0
    events.emit(Stage.FORM_FACTORS, f"form factors: {patches.n} patches x {cfg.rays_per_patch} rays", at=0.05)
    t0 = time.perf_counter()
    ff, cached, note = session_form_factors(prep, mesh, patches, cfg, cache_path(prep))
    wall["form_factors"] = time.perf_counter() - t0
    return mesh, patches, ff, cached, note


def form_factor_report(prep: Prepared, cfg: RadiosityConfig, patches: Patches, ff: FormFactors, cached: bool,
                       seconds: float) -> dict:
    """The report's account of the form factors: rays cast now, time, size, mass, gaps, cache file."""
    return {"rays_per_patch": cfg.rays_per_patch, "seed": cfg.seed, "rays": 0 if cached else ff.rays,
            "rays_when_computed": ff.rays, "seconds": round(seconds, 4),
            "seconds_when_computed": round(ff.seconds, 4), "cached": cached, "patches": patches.n,
            "nonzeros": int(ff.matrix.nnz), "mass": ff.mass(patches.area),
            "max_row_sum": float(ff.row_sums.max(initial=0.0)), "gap_rays": ff.gap_rays,
            "gaps_filled": ff.gaps_filled,
            "file": str(cache_path(prep).relative_to(prep.session.path)) if cfg.cache else None}


def indirect_share(h: np.ndarray, g: np.ndarray) -> dict:
    """Median and 99th percentile of interreflected over direct irradiance, over lit observations that have some."""
    lit = (g > 0) & (h.max(axis=-1) > 0)
    r = h.mean(axis=-1)[lit] / g[lit]
    if r.size == 0:
        return {"observations": 0, "median": 0.0, "p99": 0.0}
    return {"observations": int(r.size), "median": float(np.median(r)), "p99": float(np.percentile(r, 99))}


def rerender(prep: Prepared, scene: RadiosityScene, maps: dict[str, np.ndarray], cfg: RadiosityConfig
             ) -> tuple[np.ndarray, Rerendered]:
    """The captures re-rendered from the maps: direct light (eq. 1) plus the forward radiosity's diffuse H."""
    obs = prep.obs
    rho_d, rho_s, sigma = at_points(prep, maps)
    fwd = rendered_interreflection(scene, maps["rho_d"].reshape(-1, 3)[scene.pixels], cfg)
    seen = (obs.cos_v > 0)[None, :, None]
    indirect = np.where(seen, np.nan_to_num(rho_d)[None] / np.pi * fwd.irradiance, 0.0)
    return render_direct(obs, rho_d, rho_s, sigma) + indirect, fwd


def solver_report(fwd: Rerendered, cfg: RadiosityConfig) -> dict:
    """The forward solve's account: iterations and residual per lamp, method, what it could not trust."""
    return {"iterations": fwd.iterations, "max_iterations": max(fwd.iterations, default=0),
            "residuals": fwd.residuals, "max_residual": max(fwd.residuals, default=0.0), "methods": fwd.methods,
            "converged": all(m != "single-bounce" for m in fwd.methods), "untrusted_points": int(fwd.untrusted.sum()),
            "albedo_clipped_patches": fwd.clipped_albedo, "rho_max": cfg.rho_max, "tol": cfg.tol}


def run_radiosity(prep: Prepared, cfg: RadiosityConfig, local_cfg: LocalConfig, done: dict[str, MethodOutput],
                  events: Emitter | None = None) -> MethodOutput:
    """Method II: form factors, eq. 9 through method I's rules, 4.3 specular, fill, forward radiosity re-render.

    Its events: form factors at 5% of its part of the run, interreflection at 50%, forward radiosity at 80%.
    """
    events = events or silent()
    wall: dict[str, float] = {}
    obs, rig = prep.obs, prep.session.rig
    if prep.prune and obs.shadows_skipped:
        none = {"rays_per_patch": cfg.rays_per_patch, "seed": cfg.seed, "rays": 0, "seconds": 0.0, "cached": False,
                "mass": 0.0}
        return as_method_one(prep, local_cfg, done, "the surface has no concave vertex (it is convex), so no patch "
                             "sees another and the form-factor mass is 0: no form factors cast, no interreflection "
                             "computed, the result is method I's", {"form_factors": none}, wall, events)
    mesh, patches, ff, cached, note = radiosity_setup(prep, cfg, events, wall)
    ff_report = {**form_factor_report(prep, cfg, patches, ff, cached, wall["form_factors"]),
                 **({"cache_error": note} if note else {})}
    if ff_report["mass"] < cfg.min_mass:   # pruned or not: no mass, no interreflection (issue 5)
        return as_method_one(prep, local_cfg, done, f"form-factor mass {ff_report['mass']:.2e} < radiosity.min_mass "
                             f"{cfg.min_mass:g}: no patch sees another, no interreflection computed, the result is "
                             "method I's", {"form_factors": ff_report}, wall, events)
    events.emit(Stage.INTERREFLECTION, "interreflection from the captures", at=0.5)
    t0 = time.perf_counter()
    scene = radiosity_scene(mesh, obs, rig, patches, ff.matrix, cfg.r_max, cfg.per_column)
    inter = observed_interreflection(scene, scene_radiance(prep, scene), cfg)
    wall["interreflection"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    est = estimate_radiosity(obs, prep.images, scene, inter, rig.sensor, local_cfg,
                             fill_function(prep, local_cfg.window), cfg.lobe_rho_d).result
    wall["radiosity"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    beyond = local_cfg.variant != "paper"      # the robust variant's lobes for every pixel (docs/method-local.md)
    maps, flags = fill_and_flag(prep, est.rho_d, est.rho_s, est.sigma, est.diffuse_state, est.specular_state,
                                est.notes, local_cfg.window, local_cfg.sigma_default,
                                own_rho_d=own_rho_d_function(prep, local_cfg, inter.irradiance) if beyond else None,
                                materials=local_cfg.materials if beyond else None)
    wall["fill"] = time.perf_counter() - t0
    events.emit(Stage.FORWARD, "forward radiosity", at=0.8)
    t0 = time.perf_counter()
    predicted, fwd = rerender(prep, scene, maps, cfg)
    flat = flags.reshape(-1)
    flat[obs.pixels[fwd.untrusted]] |= np.uint32(NOTE_DIVERGED)
    wall["rerender"] = time.perf_counter() - t0
    report = {
        "variant": local_cfg.variant, "per_column": cfg.per_column, "albedo_rule": cfg.albedo_rule,
        "depth_jump": cfg.depth_jump or rig.depth_jump, "form_factors": ff_report,
        "interreflection": {"indirect_to_direct": indirect_share(inter.irradiance, scene.g_obs),
                            "interacting_patches": int(scene.interacting.sum())},
        "solver": solver_report(fwd, cfg), "interreflection_skipped": False,
        "not_modelled": "specular interreflection (4.3 assumes none): on glossy concave surfaces the light a lobe "
                        "sends into the concavity is still counted as albedo (docs/radiosity.md)",
        "flag_notes": {"NOTE_DIVERGED": NOTE_DIVERGED},
    }
    return MethodOutput(maps, flags, predicted, wall, report)


def forward_radiosity(prep: Prepared, maps: dict[str, np.ndarray], cfg: RadiosityConfig) -> np.ndarray:
    """Method II's forward model for `refscan report`: the prepared lamps re-rendered with interreflection."""
    if prep.obs.shadows_skipped:
        return render_direct(prep.obs, *at_points(prep, maps))
    mesh, patches, ff, _, _ = radiosity_setup(prep, cfg, silent(), {})
    scene = radiosity_scene(mesh, prep.obs, prep.session.rig, patches, ff.matrix, cfg.r_max, cfg.per_column)
    return rerender(prep, scene, maps, cfg)[0]
