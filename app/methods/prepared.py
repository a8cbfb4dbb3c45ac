"""What every estimation method shares: the session's mesh, observation geometry and captured values."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from app.methods.savings import shadow_rays_seconds
from app.session.store import Session
from estimation.core.fill import albedo_clusters, fill, material_values, window_mean_alike
from estimation.core.normals import NormalConfig
from estimation.core.observe import Observations, observation_geometry, select_lamps
from estimation.core.states import (
    COLUMN_INTERPOLATED,
    ESTIMATED,
    NO_SURFACE,
    NOT_ESTIMABLE,
    NOTE_LOBE_FROM_NEIGHBOURS,
    NOTE_LOBE_OF_MATERIAL,
    NOTE_LOW_NORMAL_CONFIDENCE,
    WINDOW_FILLED,
    overall_state,
    pack_flags,
)
from estimation.core.surface import GridMesh, range_to_mesh, valid_range
from estimation.planning.scene_analysis import (
    SceneAnalysis,
    analyse_scene,
    capture_has_signal,
    interreflection_possible,
    usable_for_coverage,
)
from estimation.radiosity.formfactors import GapTest


class PipelineError(ValueError):
    """The session or the request cannot be estimated; the message says why."""


@dataclass
class Prepared:
    """What every method shares: the mesh, the observation geometry and the captured values at surface pixels."""

    session: Session
    mesh: GridMesh
    obs: Observations
    images: np.ndarray                  # [P, N, 3] recorded values in the order of obs.lamps
    range_image: np.ndarray             # [R, C] the session's range scan (read once; the methods' other meshes)
    surface: np.ndarray                 # [R, C] pixels with a usable range value
    wall_s: dict[str, float]
    skipped: list[dict]                 # {"stage", "why", "saved_s", "saved_how"} per stage left out
    analysis: SceneAnalysis | None = None   # what the scene needs (estimation/planning/scene_analysis.py)
    prune: bool = True                  # False: the full path, nothing left out (for measuring the saving)
    dropped_lamps: tuple[int, ...] = ()     # captured lamps left out because they add no coverage

    def interreflection(self, rays_per_point: int = 16, seed: int = 0) -> tuple[bool, np.ndarray | None]:
        """Whether any point sees another part of the surface, and each point's share of rays that do (cached).

        None for the shares when the geometry alone decided (one locally convex piece: nothing sees anything).
        """
        a = self.analysis
        if a is None or a.interreflection is None:
            inter, share, rays = interreflection_possible(self.mesh, self.obs.points, self.obs.normals,
                                                          rays_per_point, seed)
            if a is not None:
                self.analysis = dataclasses.replace(a, interreflection=inter, sees_surface=share,
                                                    hemisphere_rays=rays)
            return inter, share
        return a.interreflection, a.sees_surface


def _surface_pixels(mesh: GridMesh) -> np.ndarray:
    """Flat pixels of the vertices with a normal, in the order observation_geometry gives its points."""
    return mesh.vertex_pixel[np.isfinite(mesh.normals).all(axis=1)]


def prepare(session: Session, prune: bool = True, lamps: Sequence[int] | None = None,
            hemisphere: bool = False) -> Prepared:
    """Load captures, build the grid mesh, the observation geometry and the scene analysis of the lamps.

    lamps defaults to the captured, not held-out lamps. With prune, what the scene does not need is left out
    and listed in `skipped` with the time it saves: shadow rays on a surface without a concave vertex, and
    lamps that add no coverage (no finite, unclipped, lit value at any point). hemisphere casts the rays that
    decide whether any surface sees another (needed by the interreflection methods only).
    """
    wall: dict[str, float] = {}
    rig = session.rig
    t0 = time.perf_counter()
    held = set(session.held_out)
    if lamps is None:
        lamps = [p for p in session.captured_lamps() if p not in held]
        missing = [p for p in session.plan if p not in session.captured_lamps()]
        if missing:
            names = ", ".join(f"captures/lamp_{p:03d}.exr" for p in missing)
            raise PipelineError(f"session {session.path}: planned captures missing: {names}")
    lamps = list(lamps)
    if not lamps:
        raise PipelineError(f"session {session.path}: no captures to estimate from")
    rng = session.read_range()
    captures = [session.read_capture(p) for p in lamps]
    wall["load"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    mesh = range_to_mesh(rng, rig)
    wall["mesh"] = time.perf_counter() - t0
    skipped: list[dict] = []
    px = _surface_pixels(mesh)
    dropped: list[int] = []
    if prune:
        signal = capture_has_signal(np.stack([c.reshape(-1, 3)[px] for c in captures]), rig.sensor)
        if not signal.all() and signal.any():
            dropped = [p for p, ok in zip(lamps, signal, strict=True) if not ok]
            captures = [c for c, ok in zip(captures, signal, strict=True) if ok]
            lamps = [p for p, ok in zip(lamps, signal, strict=True) if ok]
    t0 = time.perf_counter()
    obs = observation_geometry(mesh, rig, lamps=np.asarray(lamps), shadows=None if prune else True)
    wall["observation_geometry"] = time.perf_counter() - t0
    images = np.stack([c.reshape(-1, 3)[obs.pixels] for c in captures]).astype(np.float64)
    per_lamp = wall["observation_geometry"] / len(lamps)
    if prune:
        usable = usable_for_coverage(obs, images, rig.sensor)
        lit = usable.any(axis=1)
        if not lit.all() and lit.any():
            dropped += [int(p) for p in obs.lamps[~lit]]
            obs, images = select_lamps(obs, np.nonzero(lit)[0]), images[lit]
    if dropped:
        skipped.append({"stage": "lamps " + ",".join(map(str, dropped)),
                        "why": "no point has a finite, unclipped, lit (unshadowed) observation under them, so they "
                        "add no coverage and weigh nothing in any fit",
                        "saved_s": round(per_lamp * len(dropped), 4),
                        "saved_how": "their share of the observation geometry (measured per lamp on the kept ones); "
                        "the method stages scale with the number of captures too"})
    if obs.shadows_skipped:
        skipped.append({"stage": "shadow rays", "why": "the surface has no concave vertex, so no point can "
                        "shadow another",
                        "saved_s": round(shadow_rays_seconds(mesh, obs, rig), 4),
                        "saved_how": "timed samples: Embree scenes over 5% and 10% of the faces, 5% and 10% of "
                        f"the {int(((obs.cos_v[None] > 0) & (obs.cos_d > 0)).sum())} rays, extrapolated "
                        "linearly"})
    t0 = time.perf_counter()
    analysis = analyse_scene(mesh, obs, images, rig.sensor, hemisphere=hemisphere)
    wall["scene_analysis"] = time.perf_counter() - t0
    return Prepared(session, mesh, obs, images, rng, valid_range(rng, rig), wall, skipped, analysis, prune,
                    tuple(dropped))


def gap_test(prep: Prepared) -> GapTest:
    """Rays are followed inside the object cylinder and tested against the range scan's free space (methods II
    and III)."""
    rig = prep.session.rig
    pitch = max((rig.z_max - rig.z_min) / rig.n_rows, 2 * np.pi * rig.object_radius / rig.n_cols)
    return GapTest(prep.range_image, rig, margin=2 * pitch, start=3 * pitch)


def to_maps(prep: Prepared, values: np.ndarray, fill_value: float = np.nan) -> np.ndarray:
    """Scatter per-point values [N, K] onto the image grid [R, C, K]."""
    r, c = prep.surface.shape
    out = np.full((r * c, values.shape[1]), fill_value)
    out[prep.obs.pixels] = values
    return out.reshape(r, c, values.shape[1])


def state_map(prep: Prepared, state: np.ndarray) -> np.ndarray:
    """Per-point states [N] onto the grid [R, C]; surface pixels without a point are NOT_ESTIMABLE."""
    r, c = prep.surface.shape
    out = np.where(prep.surface.reshape(-1), NOT_ESTIMABLE, NO_SURFACE).astype(np.uint32)
    out[prep.obs.pixels] = state
    return out.reshape(r, c)


def at_points(prep: Prepared, maps: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Parameter maps sampled at the surface points: rho_d [N,3], rho_s [N,3], sigma [N]."""
    px = prep.obs.pixels
    return (maps["rho_d"].reshape(-1, 3)[px], maps["rho_s"].reshape(-1, 3)[px], maps["sigma"].reshape(-1)[px])


def captured_radiance(prep: Prepared) -> tuple[np.ndarray, np.ndarray]:
    """The captures as radiance [P, N, 3] (0 where not finite) and the pixels usable for image errors [P, N]:
    finite and unclipped."""
    sensor = prep.session.rig.sensor
    finite = np.isfinite(prep.images).all(-1)
    usable = finite & (np.where(finite[..., None], prep.images, 0.0) < sensor.saturation * (1 - 1e-6)).all(-1)
    return np.where(np.isfinite(prep.images), prep.images, 0.0) / sensor.gain, usable


# own_rho_d(points [M], rho_s [M, 3], sigma [M]) -> rho_d [M, 3], whether each has one, and note bits [M] (a misfit):
# a method's rho_d from the points' own observations with the given lobes held fixed (method I:
# estimation.local.diffuse_given_lobe)
OwnRhoD = Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


def fill_and_flag(prep: Prepared, rho_d: np.ndarray, rho_s: np.ndarray, sigma: np.ndarray, diffuse: np.ndarray,
                  specular: np.ndarray, notes: np.ndarray, window: int, sigma_default: float, *,
                  own_rho_d: OwnRhoD | None = None, materials: int | None = None
                  ) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Per-point estimates and states -> filled parameter maps (3.2) and the packed flags.

    With materials (k), a lobe that the 3.2 window fill does not give (column interpolation, or none) is the
    median lobe of the measured points of its material instead (k albedo clusters, fill.albedo_clusters; state
    WINDOW_FILLED, note NOTE_LOBE_OF_MATERIAL): surfaces are a few materials, and a column's neighbours are not
    its material (the streaks of 3.2's column interpolation).
    With own_rho_d, a point whose rho_d is not estimated but whose lobe was filled so takes rho_d from its own
    observations with that lobe (diffuse state ESTIMATED, note NOTE_LOBE_FROM_NEIGHBOURS, and what own_rho_d
    notes): fill (3.2) is then left for the points with no usable observation.

    A point whose normal confidence is low (its own observations were divided by an unsure shading term) takes
    the 3.2 window mean of the rho_d of its confident estimated neighbours on its face instead, where it has any
    (WINDOW_FILLED); it keeps its own rho_d otherwise, and its own lobe always (a lobe fitted with the point's
    own normal re-renders its captures better than a neighbour's: measured on the duck, Table 3's relative RMSE
    0.121 with the lobes filled too, 0.116 without). Either way its flags carry NOTE_LOW_NORMAL_CONFIDENCE.
    """
    low = low_confidence_notes(prep) > 0
    spec = np.concatenate([rho_s, sigma[:, None]], axis=1)
    spec_f, s_new = fill(to_maps(prep, spec), state_map(prep, specular), prep.surface, window,
                         np.array([0, 0, 0, sigma_default]))
    notes = np.asarray(notes, np.uint32).copy()
    diffuse = np.asarray(diffuse).copy()
    rho_d = np.array(rho_d, np.float64)
    if materials is not None:
        px = prep.obs.pixels
        s_pt = s_new.reshape(-1)[px]
        measured = s_pt == ESTIMATED
        labels = albedo_clusters(rho_d, measured, materials)
        lobe, has = material_values(spec_f.reshape(-1, 4)[px], measured, labels)
        take = np.isin(s_pt, (COLUMN_INTERPOLATED, NOT_ESTIMABLE)) & has
        flat_spec, flat_state = spec_f.reshape(-1, 4), s_new.reshape(-1)
        flat_spec[px[take]] = lobe[take]
        flat_state[px[take]] = WINDOW_FILLED
        notes[take] |= NOTE_LOBE_OF_MATERIAL
    if own_rho_d is not None:
        px = prep.obs.pixels
        s_pt = s_new.reshape(-1)[px]
        todo = np.nonzero((diffuse != ESTIMATED) & np.isin(s_pt, (ESTIMATED, WINDOW_FILLED, COLUMN_INTERPOLATED)))[0]
        if len(todo):
            lobe = spec_f.reshape(-1, 4)[px[todo]]
            got, ok, own_notes = own_rho_d(todo, lobe[:, :3], lobe[:, 3])
            take = todo[ok]
            rho_d[take] = got[ok]
            diffuse[take] = ESTIMATED
            notes[take] |= NOTE_LOBE_FROM_NEIGHBOURS | own_notes[ok].astype(np.uint32)
    rho_d_map, d_new = fill_unsure(to_maps(prep, rho_d), state_map(prep, diffuse), prep, low, window, 0.0)
    note_map = np.zeros(prep.surface.size, np.uint32)
    note_map[prep.obs.pixels] = notes | low_confidence_notes(prep)
    # a borrowed lobe's rho_d that the face fill of an unsure normal replaced is not the pixel's own any more
    note_map[d_new.reshape(-1) != ESTIMATED] &= ~np.uint32(NOTE_LOBE_FROM_NEIGHBOURS)
    flags = pack_flags(d_new, s_new, note_map.reshape(prep.surface.shape))
    return {"rho_d": rho_d_map, "rho_s": spec_f[..., :3], "sigma": spec_f[..., 3]}, flags


# An unsure point is filled only from confident neighbours on its own side of a crease: normals within 10 degrees.
SAME_FACE_COS = float(np.cos(np.radians(10.0)))


def fill_unsure(values: np.ndarray, state: np.ndarray, prep: Prepared, low: np.ndarray, window: int,
                placeholder: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """fill (3.2), where the estimated points of low normal confidence `low` [N] take the window mean of the
    confident estimated neighbours on their own face (window_mean_alike) when they have any (WINDOW_FILLED);
    otherwise they keep their own estimate."""
    out, new = fill(values, state, prep.surface, window, placeholder)
    unsure = np.zeros(prep.surface.size, bool)
    unsure[prep.obs.pixels] = low
    unsure = unsure.reshape(prep.surface.shape) & (state == ESTIMATED)
    if not unsure.any():
        return out, new
    normals = np.full((prep.surface.size, 3), np.nan)
    normals[prep.obs.pixels] = prep.obs.normals
    source = (state == ESTIMATED) & ~unsure
    mean, has = window_mean_alike(np.where(source[..., None], values, 0.0), source,
                                  normals.reshape(*prep.surface.shape, 3), window, SAME_FACE_COS)
    take = unsure & has
    return np.where(take[..., None], mean, out), np.where(take, WINDOW_FILLED, new).astype(new.dtype)


def low_confidence_notes(prep: Prepared) -> np.ndarray:
    """[N] NOTE_LOW_NORMAL_CONFIDENCE where the point's normal confidence is below the normals' low_confidence."""
    conf = prep.obs.normal_confidence
    if conf is None:
        return np.zeros(len(prep.obs.pixels), np.uint32)
    return np.where(conf < NormalConfig().low_confidence, NOTE_LOW_NORMAL_CONFIDENCE, 0).astype(np.uint32)


def normal_confidence_map(prep: Prepared) -> np.ndarray:
    """The normal confidence on the grid [R, C] (params.exr's normal_confidence; 0 where no surface point)."""
    conf = prep.obs.normal_confidence
    vals = np.zeros(len(prep.obs.pixels)) if conf is None else conf
    return to_maps(prep, vals[:, None].astype(np.float64), 0.0)[..., 0]


def fill_function(prep: Prepared, window: int) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """The 3.2 fill of per-point rho_d [N, 3] given their states, NaN where nothing can fill it (methods I and II)."""
    def fill_points(rho_d: np.ndarray, state: np.ndarray) -> np.ndarray:
        filled, st = fill(to_maps(prep, rho_d), state_map(prep, state), prep.surface, window, 0.0)
        filled = np.where((st == NOT_ESTIMABLE)[..., None], np.nan, filled)   # nothing to fill from
        return filled.reshape(-1, 3)[prep.obs.pixels]
    return fill_points


def coverage(flags: np.ndarray, state: Callable[[np.ndarray], np.ndarray] = overall_state) -> dict:
    """Share of surface pixels in each overall state (or in each state that `state` reads from the flags:
    diffuse_state, specular_state)."""
    n = max(1, int((overall_state(flags) != NO_SURFACE).sum()))
    st = np.where(overall_state(flags) == NO_SURFACE, NO_SURFACE, state(flags))
    return {name: float((st == v).sum() / n) for name, v in (
        ("estimated", ESTIMATED), ("window_filled", WINDOW_FILLED),
        ("column_interpolated", COLUMN_INTERPOLATED), ("not_estimable", NOT_ESTIMABLE))}


@dataclass
class MethodOutput:
    """A method's result: filled maps, flags, the captures re-rendered from it, stage times, own report fields."""

    maps: dict[str, np.ndarray]
    flags: np.ndarray
    predicted: np.ndarray          # [P, N, 3] radiance of every capture re-rendered from the estimate
    wall_s: dict[str, float]
    report: dict
