"""Method II on a whole session: the interreflected irradiance of every observation, and the estimate from it.

Inverse (4.2): for every captured lamp, the patch radiosities B_u come from the captured pixels (eq. 10),
H_u = sum_v F_uv B_v (carried to u's column: estimation/radiosity/column_light.py), and each point gets the mean of
the H_u of the patches around it. Method I's own functions then run on corrected observations (no second
copy of its fits): once on the observations with their interreflected part divided out (eq. 9, exact for a
diffuse observation), which gives rho_d; once on the observations with rho_d/pi H subtracted, which gives
rho_s and sigma with the diffuse part and its interreflection removed (4.3).
Forward: B = rho (E + H(B)) per lamp (eq. 8 with the same per-column gather), solved with a convergence
check, re-renders the captures with diffuse interreflection.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from estimation.core.observe import Observations
from estimation.core.rig import RigConfig, SensorConfig, lamp_positions
from estimation.core.states import ESTIMATED, NOTE_CLIPPED_EXCLUDED
from estimation.core.surface import GridMesh
from estimation.local import LocalConfig, LocalResult, estimate_local
from estimation.radiosity.column_light import (
    ColumnGroups,
    ColumnLight,
    PatchFrame,
    column_groups,
    column_light,
    combined_albedo,
    gather_terms,
    patch_frame,
)
from estimation.radiosity.patches import Patches, corner_split, mean_operator
from estimation.radiosity.solve import (
    PatchOps,
    RadiosityConfig,
    column_shift_factor,
    interreflection_subtracted,
    lit_irradiance,
    observed_albedo,
    patch_irradiance,
    patch_radiosity,
    ratio_corrected,
    solve_radiosity,
    unit_irradiance,
)


@dataclass(frozen=True)
class RadiosityScene:
    """Everything method II reuses across lamps: patches, their operators, F and each lamp's direct light.

    Its M points are all vertices of the radiosity mesh (the observed points and the vertices only its
    bridging quads use); their captured values are the patches' radiosity (eq. 10).
    """

    patches: Patches
    ops: PatchOps
    form_factors: sp.csr_matrix   # [U, U]
    frame: PatchFrame
    groups: ColumnGroups
    lights: list[ColumnLight]     # [P] per observed lamp
    pixels: np.ndarray            # [M] flat pixel of each point
    of_obs: np.ndarray            # [N] the point of each observed point
    g_own: np.ndarray             # [P, M] direct irradiance at the point's own column (with shadows where observed)
    shift: np.ndarray             # [P, M] eq. 10 factor from the point's column to the previous one

    @property
    def interacting(self) -> np.ndarray:
        """[U] patches that see another patch (a non-empty row of F)."""
        return np.diff(self.form_factors.indptr) > 0

    @property
    def g_obs(self) -> np.ndarray:
        """[P, N] direct irradiance with shadows of the observed points."""
        return self.g_own[:, self.of_obs]


def surface_points(mesh: GridMesh, obs: Observations) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Vertices of the radiosity mesh: pixels [M], points [M, 3], normals [M, 3] and of_obs [N].

    Observed points keep their normals (from the mesh the observations were made on); the rest take the
    radiosity mesh's.
    """
    vid = np.nonzero(np.isfinite(mesh.normals).all(axis=1))[0]
    pixels = mesh.vertex_pixel[vid]
    where = np.full(mesh.pixel_vertex.size, -1, np.int64)
    where[pixels] = np.arange(len(pixels))
    of_obs = where[obs.pixels]
    if (of_obs < 0).any():
        raise ValueError("an observed point is not a vertex of the radiosity mesh")
    normals = mesh.normals[vid].copy()
    normals[of_obs] = obs.normals
    return pixels, mesh.vertices[vid], normals, of_obs


def patch_ops(patches: Patches, mesh: GridMesh, pixels: np.ndarray) -> PatchOps:
    """The point <-> patch operators for the points at `pixels` (vertices of mesh)."""
    same, right = corner_split(patches, pixels, mesh.pixel_vertex.reshape(-1)[pixels], mesh.shape[1])
    inc = (same + right).tocsr()
    return PatchOps(same=same, right=right, corner_mean=mean_operator(inc), vertex_mean=mean_operator(inc.T))


def radiosity_scene(mesh: GridMesh, obs: Observations, rig: RigConfig, patches: Patches, f: sp.csr_matrix,
                    r_max: float, mode: str = "model") -> RadiosityScene:
    """Assemble the per-session radiosity data: point-patch operators and every lamp's direct light.

    Points that were not observed (they belong only to bridging quads) have no shadow test: unshadowed.
    """
    f = f.tocsr()
    pixels, points, normals, of_obs = surface_points(mesh, obs)
    ops = patch_ops(patches, mesh, pixels)
    pos = lamp_positions(rig)[obs.lamps]
    intensity = rig.intensity * rig.lamp_gains[obs.lamps]
    col = pixels % rig.n_cols
    g_own = intensity[:, None] * unit_irradiance(pos[:, col], points[None], normals[None])
    g_own[:, of_obs] = lit_irradiance(obs.irradiance, obs.cos_d, obs.shadowed)
    g_ref = intensity[:, None] * unit_irradiance(pos[:, (col - 1) % rig.n_cols], points[None], normals[None])
    frame = patch_frame(patches.column, ops.corner_mean, points, normals)
    groups = column_groups(f, patches.column)
    second = groups if mode == "model" else None
    lights = [column_light(f, pos[p], float(intensity[p]), patch_irradiance(g_own[p], g_ref[p], ops), frame, r_max,
                           second) for p in range(len(obs.lamps))]
    return RadiosityScene(patches, ops, f, frame, groups, lights, pixels, of_obs, g_own,
                          column_shift_factor(g_own, g_ref, r_max))


@dataclass(frozen=True)
class Interreflection:
    """The interreflected irradiance of every observation and what eq. 9 makes of it."""

    irradiance: np.ndarray      # [P, N, 3] H at each observed point under each lamp
    albedo: np.ndarray | None   # [P, N, 3] eq. 9 per patch, mean of a point's patches (albedo_rule "patch")
    patch_albedo: np.ndarray    # [U, 3] eq. 9 per patch combined over the lamps (the model's albedos)


def observed_interreflection(scene: RadiosityScene, radiance: np.ndarray, cfg: RadiosityConfig) -> Interreflection:
    """H from the captures (eq. 9's denominator, 4.2) for the radiance [P, M, 3] of the scene's points.

    The patch radiosities come from the captures (eq. 10); mode "model" first estimates the patch albedos with
    the "rescale" gather (eq. 9 per lamp, combined over lamps), then gathers with the model's two bounces.
    """
    f = scene.form_factors
    b = [patch_radiosity(radiance[p], scene.shift[p], scene.ops) for p in range(len(scene.lights))]
    e = np.stack([light.e for light in scene.lights])
    h_u = [light.rescaled @ bp if cfg.per_column != "none" else f @ bp for light, bp in zip(scene.lights, b,
                                                                                             strict=True)]
    rho = combined_albedo(np.stack([observed_albedo(bp, ep, hp) for bp, ep, hp in zip(b, e, h_u, strict=True)]), e)
    passes = cfg.model_passes if cfg.per_column == "model" else 0
    for _ in range(passes):
        h_u = []
        for light, bp in zip(scene.lights, b, strict=True):
            a, off = gather_terms(cfg.per_column, f, light, rho, scene.groups, scene.frame)
            h_u.append(a @ bp + off)
        rho = combined_albedo(np.stack([observed_albedo(bp, ep, hp) for bp, ep, hp in zip(b, e, h_u, strict=True)]),
                              e)
    h_v = [scene.ops.vertex_mean @ hp for hp in h_u]
    h = np.stack([hv[scene.of_obs] for hv in h_v])
    alb = None
    if cfg.albedo_rule in ("patch", "edge"):
        alb = np.empty_like(h)
        for p, (bp, ep, hp) in enumerate(zip(b, e, h_u, strict=True)):
            lit = (ep[:, None] + hp > 0).astype(np.float64)
            own = None
            if cfg.albedo_rule == "edge":
                own = observed_albedo(np.pi * radiance[p], scene.g_own[p], h_v[p], np.inf)
            alb[p] = patch_mean_albedo(scene.ops.vertex_mean, observed_albedo(bp, ep, hp, np.inf), lit, own,
                                       cfg.edge_tol)[scene.of_obs]
    return Interreflection(h, alb, rho)


def patch_mean_albedo(vertex_mean: sp.csr_matrix, patch_albedo: np.ndarray, lit: np.ndarray,
                      own: np.ndarray | None, tol: float) -> np.ndarray:
    """A vertex's albedo [M, 3] from its lit (lit [U, 3] per channel) patches' eq. 9 albedos [U, 3] (4.2): their
    mean, or with own [M, 3] (the vertex's own eq. 9 value) the mean weighted by exp(-d^2/2), d = |patch - own| /
    (tol own) averaged over RGB, so that a texture edge is not blurred across while noise on a smooth albedo is
    still averaged."""
    if own is None:
        num, den = vertex_mean @ (patch_albedo * lit), vertex_mean @ lit
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
    op = vertex_mean.tocoo()
    ref = own[op.row]
    d = np.abs(patch_albedo[op.col] - ref).mean(axis=1) / (tol * np.maximum(ref.mean(axis=1), 1e-12))
    w = lit[op.col] * np.exp(-0.5 * np.minimum(d, 30.0) ** 2)[:, None]
    m = vertex_mean.shape[0]
    den = np.stack([np.bincount(op.row, weights=w[:, c], minlength=m) for c in range(3)], axis=1)
    num = np.stack([np.bincount(op.row, weights=w[:, c] * patch_albedo[op.col, c], minlength=m) for c in range(3)],
                   axis=1)
    return np.where(den > 1e-12, num / np.where(den > 1e-12, den, 1.0), own)


def diffuse_equivalent(radiance: np.ndarray, g: np.ndarray, inter: Interreflection) -> np.ndarray:
    """The radiance each observation would have without interreflection: eq. 9's rho x g/pi, [P, N, 3]."""
    if inter.albedo is not None:
        return inter.albedo * g[..., None] / np.pi
    return ratio_corrected(radiance, g, inter.irradiance)


def as_recorded(images: np.ndarray, radiance: np.ndarray, sensor: SensorConfig) -> np.ndarray:
    """Corrected radiance back to recorded values; clipped and missing pixels keep their recorded value."""
    keep = ~np.isfinite(images).all(-1) | (np.nan_to_num(images, nan=0.0) >= sensor.saturation * (1 - 1e-6)).any(-1)
    return np.where(keep[..., None], images, radiance * sensor.gain)


@dataclass(frozen=True)
class RadiosityEstimate:
    """Method II per point before filling, and the corrected observations it came from."""

    result: LocalResult
    diffuse_pass: LocalResult    # method I on the observations with interreflection divided out (rho_d)
    specular_pass: LocalResult   # method I on the observations with rho_d/pi H subtracted (rho_s, sigma)


def estimate_radiosity(obs: Observations, images: np.ndarray, scene: RadiosityScene, inter: Interreflection,
                       sensor: SensorConfig, cfg: LocalConfig,
                       fill_diffuse: Callable[[np.ndarray, np.ndarray], np.ndarray],
                       lobe_rho_d: str = "fit") -> RadiosityEstimate:
    """rho_d from eq. 9 through method I's rule, then rho_s, sigma from the interreflection-free residual (4.3).

    lobe_rho_d "fit": where that residual's fit keeps a lobe, rho_d is the one fitted with it, so albedo and lobe
    explain the same observations (eq. 9's patch radiosity there holds some of the glint); "eq9": eq. 9's
    everywhere (the paper)."""
    radiance = np.asarray(images, np.float64) / sensor.gain
    g = scene.g_obs
    first = estimate_local(obs, as_recorded(images, diffuse_equivalent(radiance, g, inter), sensor), sensor, cfg,
                           fill_diffuse)
    rho_all = fill_diffuse(first.rho_d, first.diffuse_state)
    # no subtraction where no rho_d is known (NaN from the fill): those points' lobes stay as method I sees them
    second = estimate_local(obs, as_recorded(images, interreflection_subtracted(radiance, np.nan_to_num(rho_all),
                                                                                inter.irradiance), sensor),
                            sensor, cfg, fill_diffuse)
    notes = second.notes | (first.notes & NOTE_CLIPPED_EXCLUDED)
    rho_d, d_state = first.rho_d, first.diffuse_state
    if lobe_rho_d == "fit":
        lobe = (second.specular_state == ESTIMATED) & (second.diffuse_state == ESTIMATED)
        rho_d, d_state = np.where(lobe[:, None], second.rho_d, rho_d), np.where(lobe, second.diffuse_state, d_state)
    result = LocalResult(rho_d, second.rho_s, second.sigma, d_state, second.specular_state, notes, second.sd_sigma)
    return RadiosityEstimate(result, first, second)


@dataclass(frozen=True)
class Rerendered:
    """The forward solve of every lamp: interreflected irradiance at the points and the solver's account."""

    irradiance: np.ndarray      # [P, N, 3]
    iterations: list[int]       # per lamp
    residuals: list[float]      # per lamp (relative, max norm)
    methods: list[str]          # per lamp: fixed-point, gmres or single-bounce
    untrusted: np.ndarray       # [N] bool points next to a patch the solve could not settle, or with rho > rho_max
    clipped_albedo: int         # patches whose albedo was clipped to rho_max for the solve


def rendered_interreflection(scene: RadiosityScene, rho_points: np.ndarray, cfg: RadiosityConfig) -> Rerendered:
    """Forward radiosity (eq. 8, E_u = 0 emission, the dark room) of every lamp from albedos [M, 3] at the points.

    Returns H and the untrusted mask at the observed points.
    """
    f = scene.form_factors
    rho_raw = scene.ops.corner_mean @ np.nan_to_num(rho_points, nan=0.0)
    over = (rho_raw > cfg.rho_max).any(axis=1) & scene.interacting
    rho_u = np.clip(rho_raw, 0.0, cfg.rho_max)
    h = np.zeros((len(scene.lights), len(scene.of_obs), 3))
    untrusted = over.copy()
    iters, res, methods = [], [], []
    for p, light in enumerate(scene.lights):
        a, off = gather_terms(cfg.per_column, f, light, rho_u, scene.groups, scene.frame)
        sol = solve_radiosity(a, rho_u * (light.e[:, None] + off), rho_u, cfg.tol, cfg.max_iter)
        h[p] = (scene.ops.vertex_mean @ (a @ sol.radiosity + off))[scene.of_obs]
        untrusted |= sol.untrusted
        iters.append(sol.iterations)
        res.append(sol.residual)
        methods.append(sol.method)
    point_untrusted = (scene.ops.vertex_mean @ untrusted.astype(np.float64))[scene.of_obs] > 0
    return Rerendered(h, iters, res, methods, point_untrusted, int(over.sum()))
