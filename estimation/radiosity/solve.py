"""Inverse and forward radiosity on the grid patches (seed paper section 4, eqs. 8-10).

Units, and the scale between the radiosity and Torrance-Sparrow models (derived, not tuned): a Lambertian
surface of albedo rho under irradiance E has exitance (radiosity) B = rho E and radiance B/pi in every
direction. So the radiosity observed at a pixel is B = pi L, eq. 1's diffuse term (rho_d/pi) E cos(theta_d)
is the same law with E = Y/D^2, and the radiosity albedo of eq. 8/9 *is* rho_d: the factor between the two
models is exactly pi on the radiance side and 1 on the albedo.

Per-column lighting (RIG.md) is estimation/radiosity/column_light.py's; this module is the radiosity itself: patch
radiosity and irradiance from the captures (eq. 10), eq. 9, the corrected observations, the forward solve.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from estimation.core.config_table import EstimationConfigError, check_values, config_from_table

# how estimation/radiosity/column_light.py carries light between columns
PER_COLUMN_MODES = ("none", "rescale", "model")
ALBEDO_RULES = ("patch", "edge", "vertex")
LOBE_RHO_D = ("fit", "eq9")
TINY = 1e-12


class RadiosityConfigError(EstimationConfigError):
    """A [radiosity] setting in configs/estimation.toml is invalid; the message names the key."""


@dataclass(frozen=True)
class RadiosityConfig:
    """Knobs of method II ([radiosity] in configs/estimation.toml)."""

    rays_per_patch: int = 64      # cosine rays per patch for the form factors (quality vs. time)
    seed: int = 0                 # of the form-factor rays
    gap_passes: int = 2           # a ray through a gap in the scan takes a neighbouring ray's target (sweeps; 0: off)
    cache: bool = True            # keep the form factors in results/radiosity/ for re-estimation
    per_column: str = "model"     # how v's radiosity is carried to u's column: model, rescale (paper), none
    model_passes: int = 1         # "model": re-estimates of the albedos the two model bounces use
    depth_jump: float = 0.1       # range step (m) up to which the radiosity surface bridges neighbours; 0: the rig's
    albedo_rule: str = "edge"     # "patch": eq. 9 per patch then the mean of a vertex's patches (paper); "edge":
                                  # that mean weighted by agreement with the vertex's own eq. 9 value; "vertex"
    edge_tol: float = 0.1         # "edge": a patch counts with weight exp(-d^2/2), d = relative albedo difference/this
    lobe_rho_d: str = "fit"       # where a lobe is estimated, rho_d: "fit" (fitted with the lobe, 4.3), "eq9" (paper)
    r_max: float = 4.0            # largest Lambert / column rescaling factor (eq. 10) accepted
    min_mass: float = 1e-4        # form-factor mass below this: no patch sees another, interreflection skipped
    rho_max: float = 1.0          # forward solve: albedos above this are clipped to it and the points flagged
    tol: float = 1e-6             # forward solve: relative update / residual (max norm)
    max_iter: int = 200           # forward solve: fixed-point iterations (and GMRES iterations) at most

    def __post_init__(self) -> None:
        checks = [
            (self.rays_per_patch >= 1, "rays_per_patch", "an integer >= 1"),
            (self.seed >= 0, "seed", "an integer >= 0"),
            (self.gap_passes >= 0, "gap_passes", "an integer >= 0"),
            (self.per_column in PER_COLUMN_MODES, "per_column", " or ".join(repr(m) for m in PER_COLUMN_MODES)),
            (self.model_passes >= 1, "model_passes", "an integer >= 1"),
            (self.albedo_rule in ALBEDO_RULES, "albedo_rule", " or ".join(repr(m) for m in ALBEDO_RULES)),
            (self.edge_tol > 0, "edge_tol", "> 0"),
            (self.lobe_rho_d in LOBE_RHO_D, "lobe_rho_d", " or ".join(repr(m) for m in LOBE_RHO_D)),
            (self.depth_jump >= 0, "depth_jump", ">= 0 (0: the rig's mesh.depth_jump)"),
            (self.r_max >= 1, "r_max", ">= 1"),
            (0 <= self.min_mass < 1, "min_mass", "in [0, 1)"),
            (0 < self.rho_max <= 2, "rho_max", "in (0, 2]"),
            (0 < self.tol < 1, "tol", "in (0, 1)"),
            (self.max_iter >= 1, "max_iter", "an integer >= 1"),
        ]
        check_values(self, "radiosity", checks, RadiosityConfigError)


def radiosity_config_from_dict(table: dict) -> RadiosityConfig:
    """Build a RadiosityConfig from the [radiosity] table; unknown keys and wrong types name the key."""
    return config_from_table(RadiosityConfig, table, "radiosity", RadiosityConfigError)


def unit_irradiance(lamp_pos: np.ndarray, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """cos+(theta_d)/D^2 of a unit point lamp at lamp_pos seen from points with unit normals (eq. 1), no shadows."""
    d = np.asarray(lamp_pos, np.float64) - points
    d2 = np.einsum("...k,...k->...", d, d)
    cos = np.einsum("...k,...k->...", d, normals) / np.sqrt(np.maximum(d2, TINY))
    return np.maximum(cos, 0.0) / np.maximum(d2, TINY)


def lit_irradiance(irradiance: np.ndarray, cos_d: np.ndarray, shadowed: np.ndarray) -> np.ndarray:
    """Direct irradiance Y cos(theta_d)/D^2 of each observation with shadows (eq. 9's direct term) [P, N]."""
    return np.where(shadowed, 0.0, irradiance.astype(np.float64) * np.maximum(cos_d.astype(np.float64), 0.0))


def column_shift_factor(g_own: np.ndarray, g_ref: np.ndarray, r_max: float) -> np.ndarray:
    """Eq. 10: Lambert (and inverse-square) factor carrying a pixel's value from its column to the reference one.

    g_own, g_ref: the pixel's direct irradiance with the lamp at its own and at the reference column. An unlit
    pixel (g_own = 0: only interreflected light) keeps its value (factor 1); the factor is clipped to r_max.
    """
    lit = g_own > TINY
    return np.where(lit, np.clip(g_ref / np.where(lit, g_own, 1.0), 0.0, r_max), 1.0)


@dataclass(frozen=True)
class PatchOps:
    """Sparse operators between the M points of the radiosity surface and its U patches."""

    same: sp.csr_matrix      # [U, M] corners in the patch's reference column
    right: sp.csr_matrix     # [U, M] corners in the next column
    corner_mean: sp.csr_matrix  # [U, M] mean over a patch's corners
    vertex_mean: sp.csr_matrix  # [M, U] mean over the patches around a point (4.2)


def patch_radiosity(radiance: np.ndarray, shift: np.ndarray, ops: PatchOps) -> np.ndarray:
    """B_u = pi x mean of the patch's pixel radiances, each carried to the reference column (eq. 10), [U, 3].

    radiance [M, 3] of one capture (NaN pixels are left out of the mean); shift [M] from column_shift_factor.
    """
    ok = np.isfinite(radiance).all(axis=1).astype(np.float64)
    lv = np.where(ok[:, None] > 0, radiance, 0.0)
    num = ops.same @ (lv * ok[:, None]) + ops.right @ (lv * (ok * shift)[:, None])
    den = ops.same @ ok + ops.right @ ok
    return np.pi * num / np.where(den > 0, den, 1.0)[:, None]


def patch_irradiance(g_own: np.ndarray, g_ref: np.ndarray, ops: PatchOps) -> np.ndarray:
    """E_u: direct irradiance of a patch with the lamp at its reference column, mean over corners [U].

    A corner in the next column uses g_ref (its irradiance from the lamp at the reference column), masked by
    its own-column shadow state; g_own is already shadow-masked.
    """
    num = ops.same @ g_own + ops.right @ np.where(g_own > TINY, g_ref, 0.0)
    den = np.asarray(ops.same.sum(axis=1) + ops.right.sum(axis=1)).reshape(-1)
    return num / np.where(den > 0, den, 1.0)


def observed_albedo(b: np.ndarray, e: np.ndarray, h: np.ndarray, rho_max: float = 1.0) -> np.ndarray:
    """Eq. 9: rho_u = B_u / (E_u + H_u) per channel, in [0, rho_max]; 0 where nothing lights the patch."""
    den = e[:, None] + h
    ok = den > TINY
    return np.where(ok, np.clip(b / np.where(ok, den, 1.0), 0.0, rho_max), 0.0)


def ratio_corrected(radiance: np.ndarray, g: np.ndarray, h: np.ndarray) -> np.ndarray:
    """L g / (g + H): the radiance the point would have with its direct light only (eq. 9 on a diffuse view).

    For a diffuse observation L = rho/pi (g + H) this is exactly rho/pi g, so method I's eq. 5 on it returns
    eq. 9's rho; radiance [P, N, 3], g [P, N] direct irradiance with shadows, H [P, N, 3] interreflected.
    """
    den = g[..., None] + h
    ok = den > TINY
    return np.where(ok, radiance * g[..., None] / np.where(ok, den, 1.0), radiance)


def interreflection_subtracted(radiance: np.ndarray, rho_d: np.ndarray, h: np.ndarray) -> np.ndarray:
    """L - rho_d/pi H: each observation without its diffusely interreflected radiance (4.3), [P, N, 3]."""
    return radiance - rho_d[None] / np.pi * h


@dataclass(frozen=True)
class Solve:
    """A forward radiosity solve B = rho (E + H(B)) (eq. 8 with the dark room, E_u = 0 emission)."""

    radiosity: np.ndarray   # [U, 3]
    iterations: int
    residual: float         # max-norm of B - S - rho A B relative to that of S
    converged: bool
    method: str             # "fixed-point", "gmres", or "single-bounce" (neither converged)
    untrusted: np.ndarray   # [U] bool patches whose interreflection the solve could not settle


def solve_radiosity(a: sp.csr_matrix, source: np.ndarray, rho: np.ndarray, tol: float = 1e-6,
                    max_iter: int = 200) -> Solve:
    """B = S + rho (A @ B) by guarded fixed-point iteration, GMRES if that stalls, single bounce if both fail.

    S = rho (E + offset) [U, 3], rho [U, 3], A [U, U]. The fixed point stops when the update is below tol of
    B (max norm) or when successive updates stop shrinking (contraction >= 1: the series diverges, e.g. an
    albedo above 1 in a closed cavity). GMRES then solves (I - rho A) B = S per channel; its result is kept
    only if its true residual is below 10 tol and it is physical (B >= 0). Otherwise B is the single-bounce
    S + rho A S and every patch that receives interreflected light is marked untrusted.
    """
    s_norm = max(float(np.abs(source).max(initial=0.0)), TINY)
    interacting = np.asarray(abs(a).sum(axis=1)).reshape(-1) > 0

    def residual(b: np.ndarray) -> float:
        return float(np.abs(b - source - rho * (a @ b)).max(initial=0.0)) / s_norm

    b = source.copy()
    prev = np.inf
    k = 0
    for k in range(1, max_iter + 1):
        new = source + rho * (a @ b)
        step = float(np.abs(new - b).max(initial=0.0))
        b = new
        if not np.isfinite(step):
            break
        if step <= tol * max(float(np.abs(b).max(initial=0.0)), TINY):
            res = residual(b)
            return Solve(b, k, res, True, "fixed-point", np.zeros(len(b), bool))
        if k > 3 and step >= prev:
            break
        prev = step
    out = np.empty_like(source)
    iters = [k]
    ok = True
    for c in range(source.shape[1]):
        rc = rho[:, c]
        op = spla.LinearOperator(a.shape, matvec=lambda x, rc=rc: x - rc * (a @ x), dtype=np.float64)
        count = [0]

        def cb(_r: object, count: list[int] = count) -> None:
            count[0] += 1

        x, info = spla.gmres(op, source[:, c], rtol=tol, atol=0.0, restart=min(50, len(rc)), maxiter=max_iter,
                             callback=cb, callback_type="legacy")
        iters.append(count[0])
        out[:, c] = x
        ok &= info == 0 and bool(np.isfinite(x).all())
    res = residual(out) if np.isfinite(out).all() else np.inf
    if ok and res <= 10 * tol and out.min(initial=0.0) >= -tol * s_norm:
        return Solve(out, sum(iters), res, True, "gmres", np.zeros(len(out), bool))
    single = source + rho * (a @ source)
    return Solve(single, sum(iters), res, False, "single-bounce", interacting)
