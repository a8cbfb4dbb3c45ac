"""Forward simulator: range and texture images of a scene on the rotating rig, with global illumination.

Texture radiance is a path tracer with next-event estimation to the point lamps: the direct term at the
pixel's own surface point is computed exactly (one shadow ray per lamp, no noise), the indirect term by
Monte Carlo paths sampled from the RIG.md BRDF (cosine lobe + Gaussian facet lobe, one-sample MIS mixture),
up to `bounces` reflections after the first. Every path of column j is lit by the lamps at their column-j
positions (RIG.md: the lamps turn with the rig). Several lamps add linearly, and path directions do not
depend on which lamps are on, so renders with the same seed are exactly linear in the lamp set.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from estimation.core.brdf import brdf, dot, half_angle, normalize, reflected_radiance, tangent_frame
from estimation.core.raycast import offset_origins
from estimation.core.rig import RigConfig, camera_rays, lamp_positions
from sim.scenes import Scene
from sim.tracer import SceneTracer, SurfaceHits


@dataclass(frozen=True)
class RenderSettings:
    """Quality knobs of the path tracer."""

    spp: int = 16            # indirect paths per pixel
    bounces: int = 3         # reflections after the first surface; 0 = direct only
    seed: int = 0
    batch: int = 1 << 17     # paths traced together

    def __post_init__(self) -> None:
        if self.spp < 1:
            raise ValueError(f"render: spp = {self.spp} must be >= 1")
        if self.bounces < 0:
            raise ValueError(f"render: bounces = {self.bounces} must be >= 0")


@dataclass(frozen=True)
class Lights:
    """Point lamps per ray: positions [N, n_lit, 3] and intensities Y*gain [n_lit]."""

    positions: np.ndarray
    intensity: np.ndarray

    def take(self, idx: np.ndarray) -> Lights:
        """The lights of a subset of rays."""
        return Lights(self.positions[idx], self.intensity)


def _material(scene: Scene, hits: SurfaceHits) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return scene.material(hits.prim, hits.bary, hits.points)


def direct_light(
    tracer: SceneTracer, points: np.ndarray, normals: np.ndarray, wo: np.ndarray,
    mats: tuple[np.ndarray, np.ndarray, np.ndarray], lights: Lights,
) -> np.ndarray:
    """Radiance towards wo from every lamp, with a shadow ray each (eq. 1 summed over lamps), [N, 3]."""
    rho_d, rho_s, sigma = mats
    out = np.zeros((len(points), 3))
    cos_v = dot(normals, wo)
    eps = tracer.offset()
    for k, y in enumerate(lights.intensity):
        to_lamp = lights.positions[:, k] - points
        dist = np.linalg.norm(to_lamp, axis=1)
        l_dir = to_lamp / dist[:, None]
        cos_d = dot(normals, l_dir)
        lit = (cos_d > 0) & (cos_v > 0) & (y > 0)
        if not lit.any():
            continue
        idx = np.nonzero(lit)[0]
        o = offset_origins(points[idx], normals[idx], l_dir[idx], eps)
        shadow = tracer.occluded(o, l_dir[idx], dist[idx] - 2 * eps)
        idx = idx[~shadow]
        th = half_angle(normals[idx], l_dir[idx], wo[idx])
        out[idx] += (y / dist[idx] ** 2)[:, None] * reflected_radiance(
            cos_d[idx], cos_v[idx], th, rho_d[idx], rho_s[idx], sigma[idx])
    return out


def _lobe_pdf_h(cos_h: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Solid-angle density of H when theta_r is Rayleigh(sigma) (a 2D Gaussian on the tangent plane)."""
    th = np.arccos(np.clip(cos_h, -1.0, 1.0))
    sin_t = np.sin(th)
    ratio = np.where(th > 1e-6, th / np.where(sin_t > 0, sin_t, 1.0), 1.0)
    return ratio * np.exp(-0.5 * (th / sigma) ** 2) / (2 * np.pi * sigma**2)


def sample_brdf(
    normals: np.ndarray, wo: np.ndarray, mats: tuple[np.ndarray, np.ndarray, np.ndarray],
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Draw wi from the mixture of a cosine lobe and the Gaussian facet lobe; return wi and f*cos/pdf [N, 3].

    The weight is zero for samples below the horizon or of zero pdf (the path then ends).
    """
    rho_d, rho_s, sigma = mats
    n = len(normals)
    md, ms = rho_d.mean(axis=1), rho_s.mean(axis=1)
    w_s = np.where(md + ms > 0, ms / np.where(md + ms > 0, md + ms, 1.0), 0.0)
    t1, t2 = tangent_frame(normals)
    r1, r2, r3 = rng.random(n), rng.random(n), rng.random(n)
    use_spec = r3 < w_s
    # cosine-weighted hemisphere
    rad = np.sqrt(r1)
    phi = 2 * np.pi * r2
    wi_cos = (rad * np.cos(phi))[:, None] * t1 + (rad * np.sin(phi))[:, None] * t2 \
        + np.sqrt(np.maximum(0.0, 1 - r1))[:, None] * normals
    # Gaussian facet lobe: theta_h ~ Rayleigh(sigma), mirror wo about H
    th = sigma * np.sqrt(-2.0 * np.log(np.maximum(1.0 - r1, 1e-300)))
    th_ok = th < np.pi / 2
    h = (np.sin(th) * np.cos(phi))[:, None] * t1 + (np.sin(th) * np.sin(phi))[:, None] * t2 \
        + np.cos(th)[:, None] * normals
    wi_spec = 2 * dot(wo, h)[:, None] * h - wo
    wi = normalize(np.where(use_spec[:, None], wi_spec, wi_cos))
    # mixture pdf of the chosen direction under both strategies (one-sample balance heuristic)
    cos_i = dot(normals, wi)
    hh = normalize(wi + wo)
    vh = dot(wo, hh)
    pdf_spec = np.where(vh > 0, _lobe_pdf_h(dot(normals, hh), sigma) / (4 * np.maximum(vh, 1e-12)), 0.0)
    pdf = (1 - w_s) * np.maximum(cos_i, 0.0) / np.pi + w_s * pdf_spec
    ok = (cos_i > 1e-9) & (dot(normals, wo) > 1e-9) & (pdf > 0) & np.where(use_spec, th_ok, True)
    f = brdf(normals, wi, wo, rho_d, rho_s, sigma)
    weight = np.where(ok[:, None], f * np.maximum(cos_i, 0.0)[:, None] / np.where(ok, pdf, 1.0)[:, None], 0.0)
    return wi, weight


def trace_indirect(
    tracer: SceneTracer, start: SurfaceHits, wo: np.ndarray, mats0: tuple[np.ndarray, np.ndarray, np.ndarray],
    lights: Lights, settings: RenderSettings,
) -> np.ndarray:
    """Mean indirect radiance towards wo at each start point over `spp` paths, [N, 3] (0 if bounces = 0)."""
    n = len(start.points)
    out = np.zeros((n, 3))
    if settings.bounces == 0 or n == 0:
        return out
    rng = np.random.default_rng(settings.seed)
    total = n * settings.spp
    eps = tracer.offset()
    for s0 in range(0, total, settings.batch):
        path_pix = np.arange(s0, min(s0 + settings.batch, total)) % n
        p, nrm, w = start.points[path_pix], start.normals[path_pix], wo[path_pix]
        mats = tuple(m[path_pix] for m in mats0)
        thr = np.ones((len(path_pix), 3))
        pix = path_pix
        for _ in range(settings.bounces):
            wi, weight = sample_brdf(nrm, w, mats, rng)
            thr = thr * weight
            alive = thr.max(axis=1) > 0
            hits = tracer.intersect(offset_origins(p[alive], nrm[alive], wi[alive], eps), wi[alive])
            keep = np.nonzero(alive)[0][hits.hit]
            if len(keep) == 0:
                break
            h = SurfaceHits(hit=hits.hit[hits.hit], t=hits.t[hits.hit], points=hits.points[hits.hit],
                            normals=hits.normals[hits.hit], prim=hits.prim[hits.hit], bary=hits.bary[hits.hit])
            thr, pix, w = thr[keep], pix[keep], -wi[keep]
            p, nrm = h.points, h.normals
            mats = _material(tracer.scene, h)
            contrib = thr * direct_light(tracer, p, nrm, w, mats, lights.take(pix))
            for c in range(3):
                out[:, c] += np.bincount(pix, weights=contrib[:, c], minlength=n)
    return out / settings.spp


class Renderer:
    """Renders one scene on one rig: primary hits, range and truth are computed once and reused."""

    def __init__(self, scene: Scene, rig: RigConfig, threads: int | None = None) -> None:
        self.scene = scene
        self.rig = rig
        self.tracer = SceneTracer(scene, threads)
        origins, dirs = camera_rays(rig)
        self._dirs = dirs.reshape(-1, 3)
        self.primary = self.tracer.intersect(origins.reshape(-1, 3), self._dirs)
        self._hit_idx = np.nonzero(self.primary.hit)[0]
        self._lamps = lamp_positions(rig)
        self._mats = _material(scene, self._hits())
        self.primary_rays = len(self._dirs)

    @property
    def shape(self) -> tuple[int, int]:
        """(n_rows, n_cols)."""
        return self.rig.n_rows, self.rig.n_cols

    def _hits(self) -> SurfaceHits:
        i = self._hit_idx
        p = self.primary
        return SurfaceHits(hit=p.hit[i], t=p.t[i], points=p.points[i], normals=p.normals[i], prim=p.prim[i],
                           bary=p.bary[i])

    def range_image(self) -> np.ndarray:
        """r[i, j]: distance of the first hit from the z axis, NaN where the ray missed (RIG.md).

        Signed along e_r: a hit beyond the axis (the ray crossed it first) has r < 0, so r*e_r + z*e_z is
        always the hit point.
        """
        r = np.full(len(self._dirs), np.nan)
        pts = self.primary.points[self._hit_idx]
        r[self._hit_idx] = -np.einsum("ij,ij->i", pts[:, :2], self._dirs[self._hit_idx, :2])
        return r.reshape(self.shape)

    def true_normals(self) -> np.ndarray:
        """Unit normal [R, C, 3] of the true surface at each pixel's hit, facing the camera (NaN: no hit)."""
        return np.where(self.primary.hit[:, None], self.primary.normals, np.nan).reshape(self.shape + (3,))

    def truth(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ground-truth rho_d [R,C,3], rho_s [R,C,3], sigma [R,C] at each pixel's surface point (NaN: no surface)."""
        rho_d, rho_s, sigma = self._mats
        n = len(self._dirs)
        out = [np.full((n, 3), np.nan), np.full((n, 3), np.nan), np.full(n, np.nan)]
        for o, v in zip(out, (rho_d, rho_s, sigma), strict=True):
            o[self._hit_idx] = v
        r, c = self.shape
        return out[0].reshape(r, c, 3), out[1].reshape(r, c, 3), out[2].reshape(r, c)

    def _lights(self, lamps: Sequence[int]) -> Lights:
        lamps = np.asarray(sorted(set(int(p) for p in lamps)), np.int64)
        if lamps.size and (lamps.min() < 0 or lamps.max() >= self.rig.n_lamps):
            raise ValueError(f"render: lamp index out of range 0..{self.rig.n_lamps - 1}: {lamps.tolist()}")
        cols = self._hit_idx % self.rig.n_cols
        pos = np.transpose(self._lamps[lamps][:, cols], (1, 0, 2)) if lamps.size else np.zeros((len(cols), 0, 3))
        return Lights(pos, self.rig.intensity * self.rig.lamp_gains[lamps])

    def capture(self, lamps: Sequence[int], settings: RenderSettings = RenderSettings()) -> np.ndarray:
        """Texture image [R, C, 3] of linear radiance with the given lamps lit (0 where the ray missed)."""
        hits = self._hits()
        wo = -self._dirs[self._hit_idx]
        lights = self._lights(lamps)
        rad = direct_light(self.tracer, hits.points, hits.normals, wo, self._mats, lights)
        rad += trace_indirect(self.tracer, hits, wo, self._mats, lights, settings)
        img = np.zeros((len(self._dirs), 3))
        img[self._hit_idx] = rad
        r, c = self.shape
        return img.reshape(r, c, 3)
