"""What a scene needs before it is estimated: self-shadowing, surfaces that see each other, specular signal, lamps.

Pure functions on the grid mesh, the observation geometry and the captured values. The pipeline
(app/methods/prepared.py) calls them to leave out what a scene does not need (DESIGN.md, "How to make it fast"), and
any method can call them for its own decisions:

- self-shadowing is possible only where the surface has a concave vertex (observe.concave_vertices);
- a point needs an indirect term only if its hemisphere sees another part of the surface. A connected grid
  mesh without a concave vertex is locally convex, and no point of it sees another; otherwise (a concave
  vertex, or several pieces split at depth jumps) cosine-distributed rays from every point decide;
- a point is specular-measurable when an observation of it can carry a specular signal: one near the mirror
  direction (eq. 4's T_BOTH) or one where the largest lobe the object may have (classify.specular_bound)
  rises above the sensor noise;
- a lamp adds no coverage when no point has a usable observation under it (all shadowed, unlit, NaN or
  clipped): its captures weigh nothing in any fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from estimation.core.observe import T_BOTH, Observations, concave_vertices
from estimation.core.raycast import RayCaster, surface_offset
from estimation.core.rig import SensorConfig
from estimation.core.surface import GridMesh
from estimation.planning.classify import ModelClassConfig, negligible_specular
from estimation.radiosity.formfactors import cosine_directions, stratified_square


@dataclass(frozen=True)
class SceneAnalysis:
    """The geometric and photometric facts that decide which stages a scene needs."""

    self_shadow: bool                 # some vertex is concave: a point may shadow another
    components: int                   # connected pieces of the grid mesh
    interreflection: bool | None      # some point's hemisphere sees another part of the surface (None: not asked)
    sees_surface: np.ndarray | None   # [N] share of a point's cosine rays that hit the surface (None: not cast)
    hemisphere_rays: int              # rays cast to decide interreflection (0 when geometry alone decided)
    tboth: np.ndarray                 # [N] usable T_BOTH observations of each point
    signal: np.ndarray                # [N] usable observations whose bounded specular term is above the noise
    lamp_usable: np.ndarray           # [P] usable observations under each lamp

    def specular_measurable(self, min_tboth: int = 2, use_signal: bool = False) -> np.ndarray:
        """[N] points with at least min_tboth T_BOTH observations (or, with use_signal, any signal-carrying one)."""
        out = self.tboth >= min_tboth
        return out | (self.signal > 0) if use_signal else out


def self_shadow_possible(mesh: GridMesh) -> bool:
    """True when a vertex of the mesh is concave (the only place a surface can shadow itself)."""
    return bool(len(mesh.faces)) and bool(concave_vertices(mesh).any())


def mesh_components(mesh: GridMesh) -> int:
    """Number of connected pieces of the mesh (triangles sharing a vertex are connected)."""
    if len(mesh.faces) == 0:
        return 0
    f = mesh.faces
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    adj = sp.csr_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(len(mesh.vertices),) * 2)
    _, labels = connected_components(adj, directed=False)
    return int(len(np.unique(labels[np.unique(f)])))


def surface_visibility(caster: RayCaster, points: np.ndarray, normals: np.ndarray, rays_per_point: int,
                       seed: int = 0) -> np.ndarray:
    """[N] share of rays_per_point cosine-distributed (stratified) rays from each point that hit the surface."""
    n = len(points)
    if n == 0:
        return np.zeros(0)
    rng = np.random.default_rng(seed)
    u1, u2 = stratified_square(n, rays_per_point, rng)
    nrm = np.repeat(np.asarray(normals, np.float64), rays_per_point, axis=0)
    dirs = cosine_directions(nrm, u1.reshape(-1), u2.reshape(-1))
    scale = float(np.ptp(caster.vertices, axis=0).max())
    origins = np.repeat(np.asarray(points, np.float64), rays_per_point, axis=0) + surface_offset(scale) * 10 * nrm
    hit = caster.first_prim(origins, dirs) >= 0
    return hit.reshape(n, rays_per_point).mean(axis=1)


def interreflection_possible(mesh: GridMesh, points: np.ndarray, normals: np.ndarray, rays_per_point: int = 16,
                             seed: int = 0, caster: RayCaster | None = None,
                             ) -> tuple[bool, np.ndarray | None, int]:
    """Whether any point sees another part of the surface; per-point shares (None when geometry decided); rays.

    A single locally convex piece sees nothing of itself, so no ray is cast for it.
    """
    if len(mesh.faces) == 0 or len(points) == 0:
        return False, None, 0
    if not self_shadow_possible(mesh) and mesh_components(mesh) <= 1:
        return False, None, 0
    caster = caster or RayCaster(mesh.vertices, mesh.faces)
    share = surface_visibility(caster, points, normals, rays_per_point, seed)
    return bool((share > 0).any()), share, len(points) * rays_per_point


def usable_for_coverage(obs: Observations, images: np.ndarray, sensor: SensorConfig) -> np.ndarray:
    """[P, N] observations any method can use: visible (eq. 2, unshadowed), finite and unclipped."""
    finite = np.isfinite(images).all(axis=-1)
    clipped = (np.where(finite[..., None], images, 0.0) >= sensor.saturation * (1 - 1e-6)).any(axis=-1)
    return obs.visible & finite & ~clipped


def capture_has_signal(images: np.ndarray, sensor: SensorConfig) -> np.ndarray:
    """[P] captures with at least one finite, unclipped value at a surface point (else no lamp geometry helps)."""
    finite = np.isfinite(images).all(axis=-1)
    clipped = (np.where(finite[..., None], images, 0.0) >= sensor.saturation * (1 - 1e-6)).any(axis=-1)
    return (finite & ~clipped).any(axis=1)


def specular_counts(obs: Observations, usable: np.ndarray, sensor: SensorConfig,
                    model: ModelClassConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per point [N]: usable T_BOTH observations, and usable observations whose bounded lobe exceeds the noise."""
    tboth = (usable & (obs.cls == T_BOTH)).sum(axis=0)
    signal = (usable & ~negligible_specular(obs, sensor, model)).sum(axis=0)
    return tboth.astype(np.int64), signal.astype(np.int64)


def analyse_scene(mesh: GridMesh, obs: Observations, images: np.ndarray, sensor: SensorConfig,
                  model: ModelClassConfig | None = None, rays_per_point: int = 16, seed: int = 0,
                  hemisphere: bool = True) -> SceneAnalysis:
    """All of the module's facts for one session; hemisphere=False leaves interreflection undecided (None)."""
    usable = usable_for_coverage(obs, images, sensor)
    tboth, signal = specular_counts(obs, usable, sensor, model or ModelClassConfig())
    shadow = self_shadow_possible(mesh)
    if hemisphere:
        inter, share, rays = interreflection_possible(mesh, obs.points, obs.normals, rays_per_point, seed)
    else:
        inter, share, rays = None, None, 0
    return SceneAnalysis(self_shadow=shadow, components=mesh_components(mesh), interreflection=inter,
                         sees_surface=share, hemisphere_rays=rays, tboth=tboth, signal=signal,
                         lamp_usable=usable.sum(axis=1))
