"""Per-pixel, per-lamp observation geometry and pixel classes (seed paper 2.3.3-2.3.5, eqs. 2-4).

Computed once per session geometry and reused by the planner and every estimator.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from estimation.core.brdf import dot
from estimation.core.raycast import RayCaster, offset_origins, surface_offset
from estimation.core.rig import RigConfig, lamp_positions, view_vectors
from estimation.core.surface import GridMesh

# Pixel classes under one lamp (RIG.md "Pixel classes").
NOT_VISIBLE, T_NONE, T_DIFF, T_BOTH = 0, 1, 2, 3


@dataclass(frozen=True)
class Observations:
    """Geometry of every surface pixel under every lamp; arrays [P, N] are lamp-major.

    N surface pixels are those with a grid vertex and a normal; `pixels` maps them to flat image indices.
    """

    pixels: np.ndarray     # [N] int64 flat pixel index (i*n_cols + j)
    points: np.ndarray     # [N, 3] float64
    normals: np.ndarray    # [N, 3] float64 unit
    view: np.ndarray       # [N, 3] float64 unit V = e_r of the pixel's column
    cos_v: np.ndarray      # [N] float64 cos(theta_v)
    lamps: np.ndarray      # [P] int64 lamp indices
    irradiance: np.ndarray  # [P, N] float32 Y*gain/D^2 (the lamp's scale at the point)
    cos_d: np.ndarray      # [P, N] float32 cos(theta_d)
    theta_r: np.ndarray    # [P, N] float32 angle(N, H)
    shadowed: np.ndarray   # [P, N] bool: eq. 2 holds but the ray to the lamp is blocked
    cls: np.ndarray        # [P, N] int8 NOT_VISIBLE / T_NONE / T_DIFF / T_BOTH
    interior: np.ndarray   # [N] bool: all 6 grid triangles around the vertex exist (its normal is two-sided)
    shadow_rays: int       # occlusion rays cast (0 when skipped)
    shadows_skipped: bool  # True when the surface was found convex and no shadow ray was needed
    normal_confidence: np.ndarray | None = None  # [N] the normal's confidence (normals.py); None: not estimated

    @property
    def visible(self) -> np.ndarray:
        """[P, N] eq. 2 holds and the lamp is not shadowed."""
        return self.cls != NOT_VISIBLE

    def lamp_row(self, lamp: int) -> int:
        """Row of `lamp` in the [P, N] arrays."""
        rows = np.nonzero(self.lamps == lamp)[0]
        if len(rows) == 0:
            raise KeyError(f"lamp {lamp} is not among the observed lamps")
        return int(rows[0])


def select_lamps(obs: Observations, rows: np.ndarray) -> Observations:
    """The observations of a subset of lamps (rows of the [P, N] arrays), everything per point unchanged."""
    rows = np.asarray(rows, np.int64)
    return dataclasses.replace(obs, lamps=obs.lamps[rows], irradiance=obs.irradiance[rows], cos_d=obs.cos_d[rows],
                               theta_r=obs.theta_r[rows], shadowed=obs.shadowed[rows], cls=obs.cls[rows])


def select_points(obs: Observations, idx: np.ndarray) -> Observations:
    """The observations of a subset of points (columns of the [P, N] arrays)."""
    idx = np.asarray(idx, np.int64)
    return dataclasses.replace(obs, pixels=obs.pixels[idx], points=obs.points[idx], normals=obs.normals[idx],
                               view=obs.view[idx], cos_v=obs.cos_v[idx], irradiance=obs.irradiance[:, idx],
                               cos_d=obs.cos_d[:, idx], theta_r=obs.theta_r[:, idx],
                               shadowed=obs.shadowed[:, idx], cls=obs.cls[:, idx], interior=obs.interior[idx],
                               normal_confidence=None if obs.normal_confidence is None
                               else obs.normal_confidence[idx])


def concave_vertices(mesh: GridMesh, tol: float = 1e-3) -> np.ndarray:
    """[V] bool: a grid neighbour rises above the vertex's tangent plane by more than tol x their distance.

    On a convex surface every neighbour lies on or below the tangent plane, so no mask bit is set; a fold,
    a dent or a concave junction sets the bits along it. Noise sets scattered bits: the caller decides.
    """
    pv = mesh.pixel_vertex
    up, right = (pv[:-1], pv[1:]), (pv, np.roll(pv, -1, axis=1))
    out = np.zeros(len(mesh.vertices), bool)
    ok_n = np.isfinite(mesh.normals).all(axis=1)
    for a, b in (up, up[::-1], right, right[::-1]):
        m = (a >= 0) & (b >= 0)
        va, vb = a[m], b[m]
        va, vb = va[ok_n[va]], vb[ok_n[va]]
        d = mesh.vertices[vb] - mesh.vertices[va]
        bad = dot(mesh.normals[va], d) > tol * np.linalg.norm(d, axis=1)
        out[va[bad]] = True
    return out


# Lamps per block of the per-lamp computation: bounds the [block, N, 3] float32 temporaries (~8 MB each at
# 256x256) and keeps each block's shadow rays in batches of a few hundred thousand.
LAMP_BLOCK = 8


def lamp_block_geometry(
    pos: np.ndarray, points: np.ndarray, normals: np.ndarray, view: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Squared distance D^2, unit L, cos(theta_d) and theta_r = angle(N, H) for lamps at pos [B, N, 3], float32.

    theta_r is atan2(|N x H|, N.H), accurate at small angles in float32 (arccos is not).
    """
    to_lamp = pos.astype(np.float32) - points[None]
    d2 = np.einsum("bnk,bnk->bn", to_lamp, to_lamp)
    l_dir = to_lamp / np.sqrt(d2)[..., None]
    cos_d = np.einsum("nk,bnk->bn", normals, l_dir)
    h = l_dir + view[None]
    n0, n1, n2 = normals[:, 0], normals[:, 1], normals[:, 2]
    h0, h1, h2 = h[..., 0], h[..., 1], h[..., 2]
    sin_part = np.sqrt((n1 * h2 - n2 * h1) ** 2 + (n2 * h0 - n0 * h2) ** 2 + (n0 * h1 - n1 * h0) ** 2)
    theta_r = np.arctan2(sin_part, np.einsum("nk,bnk->bn", normals, h))
    return d2, l_dir, cos_d, theta_r


def shadow_mask(
    caster: RayCaster, points: np.ndarray, normals: np.ndarray, l_dir: np.ndarray, d2: np.ndarray,
    candidates: np.ndarray, eps: float,
) -> np.ndarray:
    """[B, N] bool: the ray from a candidate point towards its lamp hits the mesh before the lamp (2.3.3)."""
    b_idx, n_idx = np.nonzero(candidates)
    out = np.zeros(candidates.shape, bool)
    if len(b_idx) == 0:
        return out
    dirs = l_dir[b_idx, n_idx].astype(np.float64)
    origins = offset_origins(points[n_idx], normals[n_idx], dirs, eps)
    occ = caster.occluded(origins, dirs, np.sqrt(d2[b_idx, n_idx]) - 2 * eps)
    out[b_idx[occ], n_idx[occ]] = True
    return out


def pixel_classes(visible: np.ndarray, theta_r: np.ndarray, theta_th1: float, theta_th2: float) -> np.ndarray:
    """Eqs. 3, 4: T_DIFF where theta_r > theta_th1, T_BOTH where theta_r <= theta_th2, T_NONE between, if visible."""
    cls = np.where(visible, T_NONE, NOT_VISIBLE).astype(np.int8)
    cls[visible & (theta_r > theta_th1)] = T_DIFF
    cls[visible & (theta_r <= theta_th2)] = T_BOTH
    return cls


def observation_geometry(
    mesh: GridMesh, rig: RigConfig, lamps: np.ndarray | None = None, shadows: bool | None = None,
    caster: RayCaster | None = None,
) -> Observations:
    """Eqs. 2-4 for every surface pixel and lamp: irradiance scale, cos_d, theta_r, shadows and class.

    shadows=None casts shadow rays unless the surface has no concave vertex (then none can occur);
    True/False force them on/off. Per-lamp quantities are computed in float32, LAMP_BLOCK lamps at a time.
    """
    lamps = np.arange(rig.n_lamps) if lamps is None else np.asarray(lamps, np.int64)
    ok = np.isfinite(mesh.normals).all(axis=1)
    vid = np.nonzero(ok)[0]
    faces_per_vertex = np.bincount(mesh.faces.reshape(-1), minlength=len(mesh.vertices))
    pixels = mesh.vertex_pixel[vid]
    points, normals = mesh.vertices[vid], mesh.normals[vid]
    view = view_vectors(rig).reshape(-1, 3)[pixels]
    cos_v = dot(normals, view)
    cols = pixels % rig.n_cols
    lamp_pos = lamp_positions(rig)[lamps]                      # [P, n_cols, 3]
    if shadows is None:
        shadows = bool(concave_vertices(mesh).any())
    shadows = bool(shadows and len(mesh.faces))
    if shadows:
        caster = caster or RayCaster(mesh.vertices, mesh.faces)
    scale = float(np.ptp(points, axis=0).max()) if len(points) else 1.0
    eps = surface_offset(scale) * 10
    n_p, n = len(lamps), len(points)
    d2 = np.empty((n_p, n), np.float32)
    cos_d = np.empty((n_p, n), np.float32)
    theta_r = np.empty((n_p, n), np.float32)
    shadowed = np.zeros((n_p, n), bool)
    p32, n32, v32 = (a.astype(np.float32) for a in (points, normals, view))
    n_rays = 0
    for s in range(0, n_p, LAMP_BLOCK):
        blk = slice(s, min(s + LAMP_BLOCK, n_p))
        d2[blk], l_dir, cos_d[blk], theta_r[blk] = lamp_block_geometry(lamp_pos[blk][:, cols], p32, n32, v32)
        if shadows:
            eq2 = (cos_v[None] > 0) & (cos_d[blk] > 0)
            shadowed[blk] = shadow_mask(caster, points, normals, l_dir, d2[blk], eq2, eps)
            n_rays += int(eq2.sum())
    eq2 = (cos_v[None] > 0) & (cos_d > 0)
    cls = pixel_classes(eq2 & ~shadowed, theta_r, rig.theta_th1, rig.theta_th2)
    gains = (rig.intensity * rig.lamp_gains[lamps]).astype(np.float32)
    return Observations(
        pixels=pixels, points=points, normals=normals, view=view, cos_v=cos_v, lamps=lamps,
        irradiance=gains[:, None] / d2, cos_d=cos_d, theta_r=theta_r, shadowed=shadowed, cls=cls,
        interior=faces_per_vertex[vid] == 6, shadow_rays=n_rays, shadows_skipped=not shadows,
        normal_confidence=mesh.confidence[vid],
    )


def observations_from_arrays(
    points: np.ndarray, normals: np.ndarray, view: np.ndarray, lamp_positions: np.ndarray, *,
    intensity: float | np.ndarray = 1.0, shadowed: np.ndarray | None = None, reliable: np.ndarray | None = None,
    theta_th1: float, theta_th2: float,
) -> Observations:
    """Eqs. 2-4 for N points of any rig: points, unit normals, unit view vectors [N, 3], lamp_positions [P, N, 3]
    (each lamp where it stood when the point was imaged), intensity [P] or a scalar, shadowed [P, N] (None: no
    shadows), reliable [N] (points whose normal may be trusted, refscan's grid-interior points; None: all), class
    thresholds in radians. The same quantities observation_geometry computes for refscan's rig."""
    points, normals, view = (np.asarray(a, np.float64) for a in (points, normals, view))
    pos = np.asarray(lamp_positions, np.float64)
    n_p, n = pos.shape[0], len(points)
    if points.shape != (n, 3) or normals.shape != (n, 3) or view.shape != (n, 3) or pos.shape != (n_p, n, 3):
        raise ValueError(f"points, normals, view must be [N, 3] and lamp_positions [P, N, 3]; got {points.shape}, "
                         f"{normals.shape}, {view.shape}, {pos.shape}")
    shadow = np.zeros((n_p, n), bool) if shadowed is None else np.asarray(shadowed, bool)
    if shadow.shape != (n_p, n):
        raise ValueError(f"shadowed must be [P, N] = {(n_p, n)}; got {shadow.shape}")
    gains = np.broadcast_to(np.asarray(intensity, np.float32), (n_p,))
    d2, _, cos_d, theta_r = lamp_block_geometry(pos, *(a.astype(np.float32) for a in (points, normals, view)))
    cos_v = dot(normals, view)
    eq2 = (cos_v[None] > 0) & (cos_d > 0)
    return Observations(
        pixels=np.arange(n, dtype=np.int64), points=points, normals=normals, view=view, cos_v=cos_v,
        lamps=np.arange(n_p, dtype=np.int64), irradiance=gains[:, None] / d2, cos_d=cos_d, theta_r=theta_r,
        shadowed=shadow & eq2, cls=pixel_classes(eq2 & ~shadow, theta_r, theta_th1, theta_th2),
        interior=np.ones(n, bool) if reliable is None else np.asarray(reliable, bool).reshape(n), shadow_rays=0,
        shadows_skipped=shadowed is None,
    )
