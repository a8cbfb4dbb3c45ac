"""Held-out lamps re-rendered by Mitsuba 3 from a method's parameters: a forward model no estimator shares.

The scene is the range-derived grid mesh with the parameters at its vertices, exactly as `refscan export` builds
it (app/methods/export/surface.py), given to Mitsuba in memory as a mesh with the PLY's vertex attributes
(`vertex_rho_d_color`, `vertex_rho_s_color`, `vertex_sigma`; app/methods/export/ply.py) read by `mesh_attribute`
textures of refscan's RIG BSDF (`refscan_rig`, one-sided, sim/mitsuba/bsdf.py). Each held-out lamp is rendered by
Mitsuba's `path` integrator with all interreflections (max_depth = the simulator's bounces + 2, Russian roulette
off) along the rig's pixel-centre rays, the lamp moved to its column-j position for column j (RIG.md), each ray
nudged by a small fraction of a pixel (mitsuba_render.py's NUDGE_COLUMN, NUDGE_ROW, in the diagonal direction
that makes it meet its own vertex on a front face: own_vertex_rays) so it does not pass exactly through it.
The render is scored against the capture with estimation.core.metrics.heldout_errors (the report's held-out
metrics), on the usable pixels whose ray meets its own vertex on a front face.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from types import ModuleType

import numpy as np

from app.methods.export.mitsuba_render import NUDGE_COLUMN, NUDGE_ROW, column_radiance, rig_rays
from app.methods.export.mitsuba_scene import rig_json
from app.methods.export.surface import ExportSurface, surface_from_maps
from app.methods.forward import prepared_for
from app.methods.prepared import captured_radiance
from app.session.store import Session
from estimation.core.metrics import heldout_errors
from estimation.core.rig import lamp_positions
from sim.mitsuba.bsdf import PLUGIN, register
from sim.mitsuba.runtime import load_mitsuba

# Reflections after the first assumed for a capture whose manifest entry does not say how it was rendered
# (a real capture: light bounces for ever; 3 is the simulator's default, sim/render.py RenderSettings).
DEFAULT_BOUNCES = 3
# The mesh attributes (the PLY's convention, ply.VERTEX_PROPERTIES) the BSDF's textures read.
ATTRIBUTES = {"rho_d": "vertex_rho_d_color", "rho_s": "vertex_rho_s_color", "sigma": "vertex_sigma"}
LAMP = "lamp"
# The nudges tried (own_vertex_rays): the signs of export's (NUDGE_COLUMN, NUDGE_ROW), the export's own first.
NUDGE_SIGNS = ((1, 1), (-1, 1), (1, -1), (-1, -1))
# How close (in row pitches) a nudged ray's first hit must be to its pixel's vertex: the nudge moves it by
# 2e-5 of a pixel, so a hit this far away is on another part of the mesh.
NEAR_VERTEX = 0.01


@dataclass(frozen=True)
class RerenderSettings:
    """How the held-out lamps are re-rendered by Mitsuba."""

    spp: int = 16                 # paths per pixel
    bounces: int | None = None    # reflections after the first; None: each capture's own (manifest), else 3
    seed: int = 0
    variant: str | None = None    # Mitsuba variant; None: cuda_ad_rgb where a GPU exists, else llvm_ad_rgb

    def __post_init__(self) -> None:
        """One-line errors naming the option."""
        if not isinstance(self.spp, int) or self.spp < 1:
            raise ValueError(f"--mitsuba-spp {self.spp!r} is invalid; expected an integer >= 1")
        if self.bounces is not None and (not isinstance(self.bounces, int) or self.bounces < 0):
            raise ValueError(f"mitsuba re-render: bounces {self.bounces!r} is invalid; expected an integer >= 0")


@dataclass(frozen=True)
class RerenderStats:
    """Mitsuba's radiance [P, R, C, 3] of each lamp, the variance of that Monte Carlo mean, the pixels whose ray
    meets its own vertex on a front face [R, C] (own_vertex_rays), and the max_depth of each lamp's render."""

    mean: np.ndarray
    variance: np.ndarray
    hit: np.ndarray
    max_depth: tuple[int, ...]


def capture_bounces(session: Session, lamp: int, settings: RerenderSettings) -> int:
    """Reflections after the first to render for this lamp: the setting, else the capture's recorded bounces."""
    if settings.bounces is not None:
        return settings.bounces
    entry = session.capture_entry(lamp) or {}
    b = entry.get("bounces")
    return int(b) if isinstance(b, int) and b >= 0 else DEFAULT_BOUNCES


def surface_mesh(mi: ModuleType, s: ExportSurface):
    """The surface as a Mitsuba mesh with vertex normals, the parameters as vertex attributes, the RIG BSDF."""
    import drjit as dr  # lazy: Dr.Jit comes with the optional Mitsuba extra

    props = mi.Properties()
    props["bsdf"] = mi.load_dict({"type": PLUGIN, "two_sided": False,
                                  **{k: {"type": "mesh_attribute", "name": a} for k, a in ATTRIBUTES.items()}})
    mesh = mi.Mesh("surface", len(s.vertices), len(s.faces), props, has_vertex_normals=True)
    p = mi.traverse(mesh)
    p["vertex_positions"] = dr.ravel(mi.Point3f(*np.asarray(s.vertices, np.float32).T))
    p["vertex_normals"] = dr.ravel(mi.Normal3f(*np.asarray(s.normals, np.float32).T))
    p["faces"] = dr.ravel(mi.Vector3u(*np.asarray(s.faces, np.uint32).T))
    p.update()
    values = {"rho_d": s.rho_d, "rho_s": s.rho_s, "sigma": s.sigma[:, None]}
    for k, a in ATTRIBUTES.items():
        v = np.nan_to_num(np.asarray(values[k], np.float32))
        mesh.add_attribute(a, v.shape[1], v.reshape(-1).tolist())
    return mesh


def render_lamps(mi: ModuleType, session: Session, maps: dict[str, np.ndarray], lamps: Sequence[int],
                 settings: RerenderSettings) -> RerenderStats:
    """Mitsuba's render of each lamp along the rig's (nudged) pixel-centre rays from the maps on the range mesh."""
    import drjit as dr  # lazy: Dr.Jit comes with the optional Mitsuba extra

    rig = session.rig
    flags = maps.get("flags", np.zeros((rig.n_rows, rig.n_cols), np.uint32))
    surface = surface_from_maps(session, {**maps, "flags": flags})
    scene = mi.load_dict({"type": "scene", "surface": surface_mesh(mi, surface),
                          LAMP: {"type": "point", "position": [0.0, 0.0, 0.0],
                                 "intensity": {"type": "uniform", "value": 1.0}}})
    params = mi.traverse(scene)
    origins, dirs, hit = own_vertex_rays(mi, scene, rig_json(rig, 0, 0), surface)
    rows, cols = hit.shape
    mean = np.zeros((len(lamps), rows, cols, 3))
    var = np.zeros_like(mean)
    depths = []
    where = lamp_positions(rig)
    sampler = mi.load_dict({"type": "independent"})
    for k, lamp in enumerate(lamps):
        bounces = capture_bounces(session, int(lamp), settings)
        depths.append(bounces + 2)
        integrator = mi.load_dict({"type": "path", "max_depth": bounces + 2, "rr_depth": bounces + 3,
                                   "hide_emitters": True})
        params[f"{LAMP}.intensity.value"] = dr.opaque(mi.Float, float(rig.intensity * rig.lamp_gains[lamp]))
        spp = settings.spp
        for j in range(cols):
            r = np.nonzero(hit[:, j])[0]
            if r.size == 0:
                continue
            params[f"{LAMP}.position"] = dr.opaque(mi.Point3f, where[lamp, j].astype(np.float32).tolist())
            params.update()
            sampler.seed(dr.opaque(mi.UInt32, _seed(settings.seed, int(lamp), j)), int(r.size * spp))
            ray = mi.RayDifferential3f(_rays(mi, np.repeat(origins[r, j], spp, axis=0),
                                             np.repeat(dirs[r, j], spp, axis=0)))
            spec, _, _ = integrator.sample(scene, sampler, ray)
            x = column_radiance(spec, r.size * spp).reshape(r.size, spp, 3)
            mean[k, r, j] = x.mean(axis=1)
            if spp > 1:
                var[k, r, j] = x.var(axis=1, ddof=1) / spp
    return RerenderStats(mean, var, hit, tuple(depths))


def own_vertex_rays(mi: ModuleType, scene: object, layout: dict, s: ExportSurface
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rig's pixel-centre rays, each nudged so that it meets its own pixel's vertex on a front face: origins,
    directions [R, C, 3] and whether it does [R, C].

    Every pixel ray passes exactly through its vertex, where six triangles meet. One fixed nudge (export's
    NUDGE_COLUMN, NUDGE_ROW) lands in one of them, and where the range mesh folds (a crease, a sheet bridging a
    depth change) that one can face away from the camera, or the ray leaves the mesh at its boundary: measured,
    134 of 392 usable pixels of a 32x32 vfold and 113 of 464 of a 32x32 duck; the one-sided BSDF shades a back
    face black. So the four diagonal nudges of that size are tried in turn, and a pixel takes the first whose
    first hit is front-facing within NEAR_VERTEX pixels of its vertex (then 4 and 4 of those pixels are left).
    """
    rows, cols = s.shape
    vertex = np.full((rows * cols, 3), np.nan)
    vertex[s.pixels[::-1]] = s.vertices[::-1]          # a seam copy never overrides its grid vertex
    pitch = (layout["z_max"] - layout["z_min"]) / rows
    base_o, dirs = rig_rays(layout)
    origins = base_o.reshape(-1, 3).copy()
    d = dirs.reshape(-1, 3)
    found = np.zeros(rows * cols, bool)
    for sc, sr in NUDGE_SIGNS:
        todo = np.nonzero(~found & np.isfinite(vertex).all(axis=1))[0]
        if todo.size == 0:
            break
        o = rig_rays(layout, (sc * NUDGE_COLUMN, sr * NUDGE_ROW))[0].reshape(-1, 3)[todo]
        si = scene.ray_intersect(_rays(mi, o, d[todo]))
        p = np.asarray(si.p, np.float64).T.reshape(-1, 3)
        n = np.asarray(si.n, np.float64).T.reshape(-1, 3)
        ok = (np.asarray(si.is_valid(), bool) & (np.einsum("ij,ij->i", n, d[todo]) < 0)
              & (np.linalg.norm(p - vertex[todo], axis=1) < NEAR_VERTEX * pitch))
        origins[todo[ok]] = o[ok]
        found[todo[ok]] = True
    return origins.reshape(rows, cols, 3), dirs, found.reshape(rows, cols)


def _rays(mi: ModuleType, o: np.ndarray, d: np.ndarray):
    """A Mitsuba ray bundle from origins and directions [n, 3]."""
    return mi.Ray3f(mi.Point3f(*(_owned(mi, c) for c in np.asarray(o).T)),
                    mi.Vector3f(*(_owned(mi, c) for c in np.asarray(d).T)))


def _owned(mi: ModuleType, a: np.ndarray):
    """A Dr.Jit Float holding a copy of a (a mapped numpy buffer's address would enter the kernel as a literal and
    recompile it for every column; sim/mitsuba/render.py)."""
    import drjit as dr  # lazy: Dr.Jit comes with the optional Mitsuba extra

    x = mi.Float(np.ascontiguousarray(a, np.float32)) + dr.opaque(mi.Float, 0.0)
    dr.eval(x)
    return x


def _seed(seed: int, lamp: int, column: int) -> int:
    """A 32-bit sampler seed per (seed, lamp, column): independent paths for every column of every lamp."""
    return int(np.random.SeedSequence([seed, lamp, column]).generate_state(1)[0])


def heldout_lamps(session: Session) -> list[int]:
    """The held-out lamps that were captured."""
    return [p for p in session.held_out if p in session.captured_lamps()]


def score(session: Session, lamps: Sequence[int], stats: RerenderStats) -> dict:
    """heldout_errors of the renders against the captures on the usable pixels whose ray hit the mesh, with the
    count of usable pixels left out because Mitsuba's ray missed the mesh there."""
    prep = prepared_for(session, lamps)
    captured, usable = captured_radiance(prep)
    usable = usable & np.isfinite(captured).all(-1)
    px = prep.obs.pixels
    pred = np.stack([m.reshape(-1, 3)[px] for m in stats.mean])
    hit = stats.hit.reshape(-1)[px]
    scored = usable & hit[None, :]
    return {"lamps": prep.obs.lamps.tolist(), "max_depth": list(stats.max_depth),
            "missed": int((usable & ~hit[None, :]).sum()), **heldout_errors(captured, pred, scored)}


def require_mitsuba(settings: RerenderSettings) -> ModuleType:
    """Mitsuba with refscan's RIG BSDF registered, or MitsubaUnavailable naming what to install."""
    mi = load_mitsuba(settings.variant)
    register(mi)
    return mi


def mitsuba_heldout(session: Session, methods: dict[str, dict[str, np.ndarray]], settings: RerenderSettings
                    ) -> dict[str, dict]:
    """Per method (name -> params maps): its held-out lamps re-rendered by Mitsuba and scored (empty without
    held-out captures). MitsubaUnavailable (one line) where the extra is not installed."""
    mi = require_mitsuba(settings)
    lamps = heldout_lamps(session)
    if not lamps:
        return {}
    out = {}
    for name, maps in methods.items():
        stats = render_lamps(mi, session, maps, lamps, settings)
        out[name] = {"renderer": f"Mitsuba {mi.__version__} {mi.variant()} path, {settings.spp} spp",
                     **score(session, lamps, stats)}
    return out
