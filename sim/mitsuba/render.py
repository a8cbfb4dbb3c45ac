"""Range and texture images of a built-in scene on the rotating rig, rendered by Mitsuba 3's own `path` integrator.

The same contract as sim.render.Renderer (RIG.md): one orthographic ray through each pixel centre (origin
R_cam e_r + z_i e_z, direction -e_r), range = distance of the first hit from the axis (signed along e_r), and per
column j the lamp at its column-j position (the lamps turn with the head): the scene's one point lamp is moved
per column (`mi.traverse` + `dr.opaque`, no recompile) and the column's rays, each repeated spp times, go to
`integrator.sample`. max_depth = bounces + 2 (camera ray, then the first surface's direct light, then `bounces`
reflections), Russian roulette off, so `bounces = 0` is direct light only and deterministic. Several lamps are
rendered one at a time and added (Mitsuba's light sampling would otherwise pick one of them at random).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from estimation.core.rig import RigConfig, camera_rays, lamp_positions
from sim.mitsuba.bsdf import register
from sim.mitsuba.runtime import load_mitsuba
from sim.mitsuba.scene import build_scene, lamp_key
from sim.render import Renderer, RenderSettings
from sim.scenes import Scene

# Where the pixel rays start, in object radii from the axis (see MitsubaRenderer.__init__).
ORIGIN_MARGIN = 1.05


@dataclass(frozen=True)
class CaptureStats:
    """A capture's mean radiance [R, C, 3] and the variance of that mean per pixel [R, C, 3] (from the spp samples)."""

    mean: np.ndarray
    variance: np.ndarray


class MitsubaRenderer:
    """Renders one scene on one rig with Mitsuba: primary hits and range computed once (as sim.render.Renderer)."""

    def __init__(self, scene: Scene, rig: RigConfig, variant: str | None = None) -> None:
        import drjit as dr  # lazy: Dr.Jit comes with the optional Mitsuba extra

        self._mi = mi = load_mitsuba(variant)
        self._dr = dr
        register(mi)
        self.scene = scene
        self.rig = rig
        self.built = build_scene(mi, scene)
        self._params = mi.traverse(self.built.scene)
        self._pos_key, self._power_key = lamp_key()
        origins, dirs = camera_rays(rig)
        # The same rays started on a cylinder just outside the object (RIG.md: nothing lies outside radius
        # object_radius, so the first hit is unchanged): Mitsuba works in float32, and rounding a 1 m origin costs
        # up to 5e-6 m of range at grazing hits on the duck's instanced ellipsoids (4x less from here; measured).
        origins = origins + (rig.r_cam - ORIGIN_MARGIN * rig.object_radius) * dirs
        self._origins, self._dirs = origins, dirs
        self._lamps = lamp_positions(rig)
        si = self.built.scene.ray_intersect(self._rays(origins.reshape(-1, 3), dirs.reshape(-1, 3)))
        self._hit = np.asarray(si.is_valid(), bool)
        self._points = np.asarray(si.p, np.float64).T.reshape(-1, 3)
        n = np.asarray(si.sh_frame.n, np.float64).T.reshape(-1, 3)
        toward = np.einsum("ij,ij->i", n, -dirs.reshape(-1, 3)) < 0
        self._normals = np.where(toward[:, None], -n, n)
        self.primary_rays = self._hit.size

    @property
    def shape(self) -> tuple[int, int]:
        """(n_rows, n_cols)."""
        return self.rig.n_rows, self.rig.n_cols

    @property
    def variant(self) -> str:
        """The Mitsuba variant rendering (llvm_ad_rgb or cuda_ad_rgb)."""
        return self._mi.variant()

    def _owned(self, a: np.ndarray):
        """A Dr.Jit Float holding a copy of a: a numpy buffer is mapped without a copy and its address enters the
        kernel as a literal, so every call would hash to a new kernel and recompile (measured: 0.2-0.4 s a call)."""
        mi, dr = self._mi, self._dr
        x = mi.Float(np.ascontiguousarray(a, np.float32)) + dr.opaque(mi.Float, 0.0)
        dr.eval(x)
        return x

    def _rays(self, o: np.ndarray, d: np.ndarray):
        mi = self._mi
        return mi.Ray3f(mi.Point3f(*(self._owned(c) for c in o.T)), mi.Vector3f(*(self._owned(c) for c in d.T)))

    def range_image(self) -> np.ndarray:
        """r[i, j]: the first hit's distance from the z axis along e_r, NaN where the ray missed (RIG.md)."""
        d = self._dirs.reshape(-1, 3)
        r = np.where(self._hit, -np.einsum("ij,ij->i", self._points[:, :2], d[:, :2]), np.nan)
        return r.reshape(self.shape)

    def hit_points(self) -> np.ndarray:
        """Mitsuba's first-hit point of every pixel ray [R, C, 3], NaN where it missed."""
        return np.where(self._hit[:, None], self._points, np.nan).reshape(*self.shape, 3)

    def truth(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ground truth rho_d [R,C,3], rho_s [R,C,3], sigma [R,C]: the scene's material (sim/scenes.py) at each
        pixel's surface point, NaN where Mitsuba's ray missed (the scene's definition, not a render)."""
        rho_d, rho_s, sigma = Renderer(self.scene, self.rig).truth()
        miss = ~self._hit.reshape(self.shape)
        return (np.where(miss[..., None], np.nan, rho_d), np.where(miss[..., None], np.nan, rho_s),
                np.where(miss, np.nan, sigma))

    def hit_normals(self) -> np.ndarray:
        """Mitsuba's shading normal at every pixel's first hit, turned towards the camera [R, C, 3], NaN on a miss."""
        return np.where(self._hit[:, None], self._normals, np.nan).reshape(*self.shape, 3)

    def capture(self, lamps: Sequence[int], settings: RenderSettings | None = None) -> np.ndarray:
        """Texture image [R, C, 3] of linear radiance with the given lamps lit (0 where the ray missed); settings
        default to RenderSettings()."""
        return self.capture_stats(lamps, settings).mean

    def capture_stats(self, lamps: Sequence[int], settings: RenderSettings | None = None) -> CaptureStats:
        """The capture and the per-pixel variance of its Monte Carlo mean (lamps added one by one)."""
        settings = settings or RenderSettings()
        lamps = sorted(set(int(p) for p in lamps))
        if lamps and (lamps[0] < 0 or lamps[-1] >= self.rig.n_lamps):
            raise ValueError(f"render: lamp index out of range 0..{self.rig.n_lamps - 1}: {lamps}")
        mi = self._mi
        integrator = mi.load_dict({"type": "path", "max_depth": settings.bounces + 2,
                                   "rr_depth": settings.bounces + 3, "hide_emitters": True})
        n_rows, n_cols = self.shape
        mean = np.zeros((n_rows, n_cols, 3))
        var = np.zeros((n_rows, n_cols, 3))
        spp = 1 if settings.bounces == 0 else settings.spp
        hit = self._hit.reshape(n_rows, n_cols)
        gains = self.rig.intensity * self.rig.lamp_gains
        for lamp in lamps:
            self._set_power(float(gains[lamp]))
            for j in range(n_cols):
                rows = np.nonzero(hit[:, j])[0]
                if rows.size == 0 or gains[lamp] == 0:
                    continue
                m, v = self._column(integrator, lamp, j, rows, spp, settings.seed)
                mean[rows, j] += m
                var[rows, j] += v
        return CaptureStats(mean, var)

    def _set_power(self, y: float) -> None:
        self._params[self._power_key] = self._dr.opaque(self._mi.Float, y)
        self._params.update()

    def _column(self, integrator, lamp: int, j: int, rows: np.ndarray, spp: int, seed: int):
        """Mean and variance of the mean over spp paths for the hit pixels of column j, lamp at its column-j spot."""
        mi, dr = self._mi, self._dr
        self._params[self._pos_key] = dr.opaque(mi.Point3f, self._lamps[lamp, j].astype(np.float32).tolist())
        self._params.update()
        o = np.repeat(self._origins[rows, j], spp, axis=0)
        d = np.repeat(self._dirs[rows, j], spp, axis=0)
        sampler = mi.load_dict({"type": "independent"})
        # opaque: a literal seed would change the kernel's hash and recompile it for every column
        sampler.seed(dr.opaque(mi.UInt32, _column_seed(seed, lamp, j)), len(o))
        ray = mi.RayDifferential3f(self._rays(o, d))
        spec, _, _ = integrator.sample(self.built.scene, sampler, ray)
        x = np.asarray(spec, np.float64).T.reshape(len(rows), spp, 3)
        var = x.var(axis=1, ddof=1) / spp if spp > 1 else np.zeros((len(rows), 3))
        return x.mean(axis=1), var


def _column_seed(seed: int, lamp: int, column: int) -> int:
    """A 32-bit sampler seed per (render seed, lamp, column): independent paths for every column of every lamp."""
    return int(np.random.SeedSequence([seed, lamp, column]).generate_state(1)[0])
