"""Ray queries against a built-in scene: Embree over its mesh, or the exact analytic sphere."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimation.core.brdf import dot, normalize
from estimation.core.raycast import RayCaster, surface_offset
from sim.scenes import Scene

# Step (m) of the central difference that gives dr/dz of a surface of revolution: far below a pixel, far above
# rounding; one-sided where it would leave [z_lo, z_hi], so a profile defined only there is never evaluated outside.
REVOLUTION_STEP = 1e-6


@dataclass(frozen=True)
class SurfaceHits:
    """Where rays met the scene: points, shading normals facing the incoming ray, material ids."""

    hit: np.ndarray      # [N] bool
    t: np.ndarray        # [N] float64, inf on a miss
    points: np.ndarray   # [N, 3]
    normals: np.ndarray  # [N, 3] unit shading normals, flipped to the side the ray came from
    prim: np.ndarray     # [N] int64 (-1 on the analytic sphere or a miss)
    bary: np.ndarray     # [N, 2]


class SceneTracer:
    """First-hit and occlusion queries for one scene, with its shading normals."""

    def __init__(self, scene: Scene, threads: int | None = None) -> None:
        self.scene = scene
        self.sphere = scene.sphere
        analytic = scene.sphere is not None or bool(scene.ellipsoids)
        self._caster = None if analytic else RayCaster(scene.mesh.vertices, scene.mesh.faces, threads)
        self._vn = scene.vertex_normals() if scene.smooth_normals else None
        self.scale = float(np.ptp(scene.mesh.bounds, axis=0).max())
        self.rays_cast = 0  # every ray sent, first-hit and occlusion alike (for rays/s figures)

    def _sphere_roots(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c, r = self.sphere
        oc = o - np.asarray(c, np.float64)
        b = dot(oc, d)
        disc = b * b - (dot(oc, oc) - r * r)
        s = np.sqrt(np.where(disc >= 0, disc, np.nan))
        return -b - s, -b + s

    def intersect(self, origins: np.ndarray, dirs: np.ndarray) -> SurfaceHits:
        """Nearest surface along each ray (dirs unit, [N, 3])."""
        o = np.asarray(origins, np.float64).reshape(-1, 3)
        d = np.asarray(dirs, np.float64).reshape(-1, 3)
        n = len(o)
        self.rays_cast += n
        if self.scene.ellipsoids:
            t, ng, prim = _ellipsoid_hits(self.scene.ellipsoids, o, d, 1e-9 * self.scale)
            hit = np.isfinite(t)
            pts = o + np.where(hit, t, 0.0)[:, None] * d
            bary = np.zeros((n, 2))
            ns = ng
        elif self.sphere is not None:
            t0, t1 = self._sphere_roots(o, d)
            t_min = 1e-12 * self.scale
            t = np.where(t0 > t_min, t0, np.where(t1 > t_min, t1, np.inf))
            t = np.where(np.isnan(t), np.inf, t)
            hit = np.isfinite(t)
            pts = o + np.where(hit, t, 0.0)[:, None] * d
            ng = normalize(pts - np.asarray(self.sphere[0]))
            prim = np.full(n, -1, np.int64)
            bary = np.zeros((n, 2))
            ns = ng
        else:
            h = self._caster.first_hit(o, d)
            hit, t, prim = h.hit, h.t, h.prim
            pts = o + np.where(hit, t, 0.0)[:, None] * d
            bary = np.stack([h.u, h.v], axis=1)
            ng = h.ng
            ns = ng
            if self._vn is not None and hit.any():
                f = self.scene.mesh.faces[prim[hit]]
                u, v = h.u[hit, None], h.v[hit, None]
                ns = ng.copy()
                ns[hit] = normalize((1 - u - v) * self._vn[f[:, 0]] + u * self._vn[f[:, 1]] + v * self._vn[f[:, 2]])
        if self.scene.revolution is not None:
            pts, ns = _onto_revolution(self.scene.revolution, pts, ns, hit)
        flip = dot(ng, d) > 0
        ns = np.where(flip[:, None], -ns, ns)
        ns = np.where(hit[:, None], ns, 0.0)
        return SurfaceHits(hit=hit, t=t, points=pts, normals=ns, prim=prim, bary=bary)

    def occluded(self, origins: np.ndarray, dirs: np.ndarray, tmax: np.ndarray) -> np.ndarray:
        """True where the segment origin + s*dir, 0 < s < tmax, meets the scene."""
        o = np.asarray(origins, np.float64).reshape(-1, 3)
        d = np.asarray(dirs, np.float64).reshape(-1, 3)
        tm = np.broadcast_to(np.asarray(tmax, np.float64), (len(o),))
        self.rays_cast += len(o)
        if self.scene.ellipsoids:
            t, _, _ = _ellipsoid_hits(self.scene.ellipsoids, o, d, 1e-9 * self.scale)
            return t < tm
        if self.sphere is None:
            return self._caster.occluded(o, d, tm)
        t0, t1 = self._sphere_roots(o, d)
        eps = 1e-9 * self.scale
        return ((t0 > eps) & (t0 < tm)) | ((t1 > eps) & (t1 < tm))

    def offset(self) -> float:
        """How far a secondary ray's origin is moved off its surface."""
        return surface_offset(self.scale)


def _onto_revolution(rev: tuple, points: np.ndarray, normals: np.ndarray, hit: np.ndarray):
    """Move hits on a faceted surface of revolution radially onto r(z), with the exact normal there (RIG.md rays
    cross the axis, so for camera rays the radial move is the exact intersection)."""
    radius, z_lo, z_hi = rev
    rxy = np.hypot(points[:, 0], points[:, 1])
    on = hit & (points[:, 2] >= z_lo) & (points[:, 2] <= z_hi) & (rxy > 0)
    if not on.any():
        return points, normals
    z = points[on, 2]
    lo, hi = np.maximum(z - REVOLUTION_STEP, z_lo), np.minimum(z + REVOLUTION_STEP, z_hi)
    slope = (radius(hi) - radius(lo)) / (hi - lo)
    e_r = points[on, :2] / rxy[on, None]
    pts, nrm = points.copy(), normals.copy()
    pts[on, :2] = radius(z)[:, None] * e_r
    nrm[on] = normalize(np.column_stack([e_r, -slope]))
    return pts, nrm


def _ellipsoid_hits(ellipsoids: tuple, o: np.ndarray, d: np.ndarray, t_min: float):
    """Nearest hit beyond t_min over exact ellipsoids: t [N] (inf on a miss), unit normals [N, 3], prim [N]."""
    n = len(o)
    best = np.full(n, np.inf)
    normal = np.zeros((n, 3))
    prim = np.full(n, -1, np.int64)
    for e in ellipsoids:
        rot, axes = np.asarray(e.rotation), np.asarray(e.axes)
        ou = ((o - np.asarray(e.centre)) @ rot) / axes          # ray in the ellipsoid's unit-sphere frame
        du = (d @ rot) / axes
        a = dot(du, du)
        b = dot(ou, du)
        disc = b * b - a * (dot(ou, ou) - 1.0)
        s = np.sqrt(np.maximum(disc, 0.0))
        t0, t1 = (-b - s) / a, (-b + s) / a
        t = np.where(t0 > t_min, t0, np.where(t1 > t_min, t1, np.inf))
        t = np.where(disc >= 0, t, np.inf)
        closer = t < best
        if closer.any():
            best = np.where(closer, t, best)
            pu = ou[closer] + t[closer, None] * du[closer]
            normal[closer] = normalize((pu / axes) @ rot.T)
            prim[closer] = e.first_face
    return best, normal, prim
