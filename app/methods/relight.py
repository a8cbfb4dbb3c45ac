"""Re-lighting from estimated parameters: the object under a virtual point light (seed paper Fig. 25).

Direct light (eq. 1 with the estimated rho_d, rho_s, sigma), optionally with shadow rays. Two views:
`front` looks at the object along -d(azimuth) with an orthographic camera (hits cast once per view, the
parameters interpolated barycentrically from the grid vertices), `unwrapped` shows the scan's own cylindrical
layout (every pixel seen from its column's camera, row 0 = z_min). Everything that does not depend on the
light is gathered once per view, so a frame is one vectorised pass over the visible points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from app.methods.forward import prepared_for
from app.methods.pipeline import FORWARD_MODELS, load_estimation_config, predict
from app.methods.prepared import at_points, captured_radiance, to_maps
from app.session.store import Session
from estimation.core.brdf import reflected_radiance
from estimation.core.observe import lamp_block_geometry, shadow_mask
from estimation.core.raycast import RayCaster, surface_offset
from estimation.core.rerender import render_direct
from estimation.core.rig import RigConfig, view_vectors
from estimation.core.surface import GridMesh, range_to_mesh

VIEWS = ("front", "unwrapped")


@dataclass(frozen=True)
class RelitSurface:
    """The scanned surface with the estimated parameters at its vertices, and a ray caster over it."""

    rig: RigConfig
    mesh: GridMesh
    rho_d: np.ndarray        # [V, 3] at each vertex
    rho_s: np.ndarray        # [V, 3]
    sigma: np.ndarray        # [V]
    caster: RayCaster | None
    eps: float               # shadow-ray origin offset (m)


@dataclass(frozen=True)
class ViewSpec:
    """How the object is looked at: front (azimuth of the camera, image size) or the unwrapped scan."""

    mode: str = "front"
    azimuth_deg: float = 0.0
    size: int = 128


@dataclass(frozen=True)
class RelightScene:
    """What every frame needs for one view, float32: the visible points with geometry and parameters."""

    rig: RigConfig
    view_spec: ViewSpec
    shape: tuple[int, int]   # (rows, cols) of the image, row 0 at the bottom
    pixels: np.ndarray       # [N] flat image index of each point
    points: np.ndarray       # [N, 3]
    normals: np.ndarray      # [N, 3]
    view: np.ndarray         # [N, 3] unit vector towards the camera
    cos_v: np.ndarray        # [N]
    rho_d: np.ndarray        # [N, 3]
    rho_s: np.ndarray        # [N, 3]
    sigma: np.ndarray        # [N]
    caster: RayCaster | None
    eps: float


def relight_surface(range_image: np.ndarray, rig: RigConfig, params: dict[str, np.ndarray]) -> RelitSurface:
    """The grid mesh of a range image with a method's parameter maps sampled at its vertices."""
    mesh = range_to_mesh(range_image, rig)
    px = mesh.vertex_pixel
    rho_d, rho_s = (np.asarray(params[k], np.float64).reshape(-1, 3)[px] for k in ("rho_d", "rho_s"))
    sigma = np.asarray(params["sigma"], np.float64).reshape(-1)[px]
    caster = RayCaster(mesh.vertices, mesh.faces) if len(mesh.faces) else None
    scale = float(np.ptp(mesh.vertices, axis=0).max()) if len(mesh.vertices) else 1.0
    return RelitSurface(rig, mesh, rho_d, rho_s, sigma, caster, surface_offset(scale) * 10)


def session_surface(session: Session, method: str) -> RelitSurface:
    """The re-lighting surface of a session's recorded results of one method."""
    return relight_surface(session.read_range(), session.rig, session.read_results(method).params)


def _usable(normals: np.ndarray, rho_d: np.ndarray, rho_s: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Points with a normal and finite parameters (sigma > 0)."""
    ok = np.isfinite(normals).all(1) & np.isfinite(rho_d).all(1) & np.isfinite(rho_s).all(1) & np.isfinite(sigma)
    return ok & (np.nan_to_num(sigma) > 0)


def _scene(s: RelitSurface, spec: ViewSpec, shape: tuple[int, int], pixels: np.ndarray, points: np.ndarray,
           normals: np.ndarray, view: np.ndarray, rho_d: np.ndarray, rho_s: np.ndarray,
           sigma: np.ndarray) -> RelightScene:
    """A RelightScene of the usable points, in float32."""
    ok = _usable(normals, rho_d, rho_s, sigma)
    n, v = normals[ok], view[ok]
    f32 = np.float32
    return RelightScene(s.rig, spec, shape, pixels[ok], points[ok].astype(f32), n.astype(f32), v.astype(f32),
                        np.einsum("ij,ij->i", n, v).astype(f32), rho_d[ok].astype(f32), rho_s[ok].astype(f32),
                        sigma[ok].astype(f32), s.caster, s.eps)


def unwrapped_scene(s: RelitSurface, spec: ViewSpec = ViewSpec("unwrapped")) -> RelightScene:
    """Every vertex at its own pixel of the scan, seen from its column's camera (V = e_r)."""
    px = s.mesh.vertex_pixel
    view = view_vectors(s.rig).reshape(-1, 3)[px]
    return _scene(s, spec, (s.rig.n_rows, s.rig.n_cols), px, s.mesh.vertices, s.mesh.normals,
                  view, s.rho_d, s.rho_s, s.sigma)


def front_rays(rig: RigConfig, azimuth_deg: float, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Orthographic rays over the object cylinder seen from an azimuth: origins, directions, V, each [size^2, 3]."""
    th = math.radians(azimuth_deg)
    d = np.array([math.cos(th), math.sin(th), 0.0])
    right = np.array([-math.sin(th), math.cos(th), 0.0])
    s = (np.arange(size) + 0.5) / size * 2 * rig.object_radius - rig.object_radius
    z = rig.z_min + (np.arange(size) + 0.5) / size * (rig.z_max - rig.z_min)
    zz, ss = np.meshgrid(z, s, indexing="ij")
    origins = (rig.r_cam * d + ss[..., None] * right + zz[..., None] * np.array([0.0, 0.0, 1.0])).reshape(-1, 3)
    dirs = np.broadcast_to(-d, origins.shape)
    return origins, dirs, np.broadcast_to(d, origins.shape)


def front_scene(s: RelitSurface, spec: ViewSpec) -> RelightScene:
    """The visible points of an orthographic front view, parameters interpolated across each hit triangle."""
    size = spec.size
    origins, dirs, view = front_rays(s.rig, spec.azimuth_deg, size)
    if s.caster is None:
        empty = np.zeros((0, 3))
        return _scene(s, spec, (size, size), np.zeros(0, np.int64), empty, empty, empty, empty, empty, np.zeros(0))
    hits = s.caster.first_hit(origins, dirs)
    idx = np.nonzero(hits.hit)[0]
    tri = s.mesh.faces[hits.prim[idx]]
    w = np.stack([1 - hits.u[idx] - hits.v[idx], hits.u[idx], hits.v[idx]], -1)

    def interp(a: np.ndarray) -> np.ndarray:
        return np.einsum("nk,nk...->n...", w, a[tri])

    normals = interp(s.mesh.normals)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    points = origins[idx] + hits.t[idx, None] * dirs[idx]
    return _scene(s, spec, (size, size), idx, points, normals, view[idx], interp(s.rho_d), interp(s.rho_s),
                  interp(s.sigma))


def view_scene(s: RelitSurface, spec: ViewSpec) -> RelightScene:
    """The scene of a view spec."""
    if spec.mode not in VIEWS:
        raise ValueError(f"re-light view {spec.mode!r}: choose one of {', '.join(VIEWS)}")
    return unwrapped_scene(s, spec) if spec.mode == "unwrapped" else front_scene(s, spec)


def light_position(rig: RigConfig, spec: ViewSpec, u: float, v: float, radius: float) -> np.ndarray:
    """World position of a light dragged to image fractions (u across, v up, 0..1), `radius` from the z axis.

    Across the image the light circles the object: all the way round in the unwrapped scan, from the
    camera's left (-90 deg) to its right (+90 deg) in the front view. Up the image it rises from z_min to z_max.
    """
    phi = 2 * math.pi * u if spec.mode == "unwrapped" else math.radians(spec.azimuth_deg) + (u - 0.5) * math.pi
    z = rig.z_min + v * (rig.z_max - rig.z_min)
    return np.array([radius * math.cos(phi), radius * math.sin(phi), z])


def light_marker(rig: RigConfig, spec: ViewSpec, light: np.ndarray) -> tuple[float, float] | None:
    """Image fractions (u, v) of a light (inverse of light_position); None when it is behind a front view."""
    phi = math.atan2(float(light[1]), float(light[0]))
    v = (float(light[2]) - rig.z_min) / (rig.z_max - rig.z_min)
    if spec.mode == "unwrapped":
        return (phi % (2 * math.pi)) / (2 * math.pi), v
    rel = (phi - math.radians(spec.azimuth_deg) + math.pi) % (2 * math.pi) - math.pi
    u = rel / math.pi + 0.5
    return (u, v) if 0.0 <= u <= 1.0 else None


def default_light(rig: RigConfig, spec: ViewSpec) -> np.ndarray:
    """A light at the lamp radius and the lamp grid's height, 30 deg to the camera's left (or mid-scan)."""
    return light_position(rig, spec, 1 / 3 if spec.mode == "front" else 0.5, (rig.z_c - rig.z_min)
                          / (rig.z_max - rig.z_min) + 0.15, rig.r_lamp)


def render_relit(scene: RelightScene, light: np.ndarray, intensity: float = 1.0,
                 shadows: bool = False) -> np.ndarray:
    """Radiance [rows, cols, 3] float32 of the view under a point light of intensity Y (0 where nothing is seen)."""
    n = len(scene.pixels)
    out = np.zeros((scene.shape[0] * scene.shape[1], 3), np.float32)
    if n == 0:
        return out.reshape(*scene.shape, 3)
    pos = np.broadcast_to(np.asarray(light, np.float32), (1, n, 3))
    d2, l_dir, cos_d, theta_r = lamp_block_geometry(pos, scene.points, scene.normals, scene.view)
    lit = (cos_d[0] > 0) & (scene.cos_v > 0)
    if shadows and scene.caster is not None:
        blocked = shadow_mask(scene.caster, scene.points.astype(np.float64), scene.normals.astype(np.float64),
                              l_dir, d2, lit[None], scene.eps)[0]
        lit &= ~blocked
    rad = reflected_radiance(np.where(lit, cos_d[0], 0.0), scene.cos_v, theta_r[0],
                             scene.rho_d, scene.rho_s, scene.sigma)
    out[scene.pixels] = (np.float32(intensity) / d2[0])[:, None] * rad
    return out.reshape(*scene.shape, 3)


@dataclass(frozen=True)
class RigLampRender:
    """A captured rig lamp re-rendered from a method's parameters with its own forward model (interreflection)."""

    lamp: int
    full: np.ndarray          # [n_rows, n_cols, 3] radiance with the method's forward model
    direct: np.ndarray        # [n_rows, n_cols, 3] radiance with direct light only (eq. 1)
    captured: np.ndarray      # [n_rows, n_cols, 3] the capture, as radiance

    @property
    def indirect_share(self) -> float:
        """Fraction of the rendered light that is interreflected."""
        total = float(self.full.sum())
        return 1.0 - float(self.direct.sum()) / total if total > 0 else 0.0

    @property
    def relative_error(self) -> float:
        """Mean |captured - rendered| over the mean captured radiance, where something was rendered."""
        seen = self.full.sum(-1) > 0
        cap = float(self.captured[seen].mean()) if seen.any() else 0.0
        return float(np.abs(self.captured[seen] - self.full[seen]).mean()) / cap if cap > 0 else 0.0


def has_forward_model(method: str) -> bool:
    """True when a method renders interreflections itself (app.methods.pipeline.FORWARD_MODELS)."""
    return method in FORWARD_MODELS


def render_rig_lamp(session: Session, method: str, lamp: int) -> RigLampRender:
    """Re-render one captured lamp from a method's results with its forward model, as `refscan report` does."""
    if lamp not in session.captured_lamps():
        raise ValueError(f"re-light: lamp {lamp} was not captured in {session.path}")
    prep = prepared_for(session, [lamp])
    maps = session.read_results(method).params
    full = predict(prep, method, maps, load_estimation_config())[0]
    direct = render_direct(prep.obs, *at_points(prep, maps))[0]
    captured = captured_radiance(prep)[0][0]
    return RigLampRender(lamp, *(to_maps(prep, a, 0.0).astype(np.float32) for a in (full, direct, captured)))
