"""Method III: inverse photon mapping (seed paper 5.2, Fig. 19, eq. 14), and a joint solver beyond the paper.

The forward model (estimation/photon/forward.py) is traced once per session; an iteration re-weights the stored
photon paths with the current reflectance and re-evaluates the gather, which gives every observation's
incoming indirect light: the irradiance E and the lobe-weighted sum S(sigma) of eq. 13. With the exact direct
term, the model of observation j of point x is

    i_hat = rho_d/pi (D_j + E_j) + rho_s (e_j lobe(theta_r,j, sigma) + S_j(sigma)) / cos(theta_v)     (eq. 13)

with D = e cos(theta_d), e = Y/D^2 (RIG.md). Eq. 14 is the sum of (i - i_hat)^2 over a point's observations.

- `paper` (Fig. 19): per iteration, (a) rho_d from the T_diff observations with the specular term ignored
  (least squares of eq. 14 in rho_d, closed form), then (b) rho_s or sigma, whichever lowers eq. 14 on the
  T_both observations more, moves by sigma_step; at most max_iterations, and each point keeps the iterate
  with its smallest eq. 14 value.
- `joint`: all three together per point with the incoming indirect light of the previous outer iteration held
  fixed (E and S(sigma) of every observation), by method I's variable projection (estimation/local.py's
  non-negative 2x2 solve, sigma grid and golden-section refinement, sensor-noise weights and lobe rules) with
  the indirect light in the bases; then the indirect light is re-rendered. Subtracting the previous indirect
  radiance and fitting eq. 1 instead cannot move rho_s where the lobe is seen only in interreflection (the
  glossy fold: no T_both observation, yet a strong specular-specular glint), and it diverges where the
  indirect light exceeds the direct light; holding the incoming light fixed in the bases does neither.

Both record eq. 14 and the elapsed time after every iteration (the paper's Fig. 24).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from estimation.core.config_table import EstimationConfigError, check_values, config_from_table
from estimation.core.fill import albedo_clusters, material_values
from estimation.core.normals import NormalConfig
from estimation.core.observe import T_BOTH, T_DIFF, Observations
from estimation.core.rig import SensorConfig
from estimation.core.states import (
    ESTIMATED,
    NOT_ESTIMABLE,
    NOTE_CLIPPED_EXCLUDED,
    NOTE_DIVERGED,
    NOTE_MISFIT,
    NOTE_SPECULAR_NOT_DETECTED,
)
from estimation.local import (
    LocalConfig,
    clipped_observations,
    nnls2,
    radiance_sd,
    to_radiance,
    usable_observations,
)
from estimation.photon.forward import (
    Gather,
    Params,
    PhotonMapConfig,
    PhotonModel,
    indirect_irradiance,
    lobe,
    model_powers,
    restrict_gather,
    specular_gather,
)

VARIANTS = ("paper", "joint")
INITIALS = ("auto", "radiosity", "local")
LOBE_FILLS = ("median", "row", "material", "hybrid")


class PhotonConfigError(EstimationConfigError):
    """A [photon] setting in configs/estimation.toml is invalid; the message names the key."""


@dataclass(frozen=True)
class PhotonConfig:
    """Knobs of method III ([photon] in configs/estimation.toml)."""

    variant: str = "joint"            # "paper" (Fig. 19) or "joint" (all parameters together per point)
    initial: str = "auto"             # initial values: "radiosity" (method II), "local" (method I), "auto": II if any
    photons: int = 400_000            # photons per captured lamp (the quality knob; the paper used 2 million)
    max_reflections: int = 3          # reflections per photon (the paper's 3)
    column_bins: int = 16             # lamp angles photons are emitted from per lamp; 0 = one per column (exact)
    radius: float = 0.008             # kernel radius of the density estimate (m)
    cos_compat: float = 0.5           # photons count at a point when their surface normal is within acos(this)
    open_rays: int = 16               # rays per point that find where interreflection can happen
    area_samples: int = 100           # surface samples per kernel disc that measure the kernel's area
    depth_jump: float = 0.0           # range step (m) up to which the photons' surface bridges neighbours; 0: rig's
    straight_jump: float = 0.1        # photons' surface: range steps up to this (m) are bridged where the surface
    straight_turn_deg: float = 5.0    # runs on straight (within this angle) across them; 0 = never
    gather_stride: int = 1            # gather at every n-th row and column (0: n_cols // 128, at least 1)
    gap_cap: float = 3.0              # incoming light from directions through gaps in the scan: at most this boost
    seed: int = 0
    max_iterations: int = 50          # paper variant (the paper's 50)
    sigma_step: float = 0.01          # paper variant: step of rho_s or sigma per iteration
    joint_iterations: int = 10        # joint variant: outer iterations at most
    tolerance: float = 1e-4           # joint variant: stop when eq. 14 falls by less than this share
    max_indirect_share: float = 0.5   # flag a point whose observed light is more than this share indirect
    min_indirect_share: float = 0.02  # joint fit: below this indirect share a point's lobe basis leaves out S
    rho_d_max: float = 1.0            # rho_d is kept <= this; a point that hits it is flagged
    row_min_sources: int = 3          # the lobe fill needs this many measured lobes in the row (window)
    lobe_fill: str = "hybrid"         # lobes not measured: "median" of the nearest measured (neighbour_fill), "row"
                                      # (5.4), "material" (the median of its albedo cluster's measured lobes),
                                      # "hybrid" (median where lobe_fill_rows hold lobe_fill_nearest, else material)
    materials: int = 4                # material: albedo clusters (estimation/core/fill.py albedo_clusters)
    lobe_fill_nearest: int = 8        # median: of this many nearest measured lobes
    lobe_fill_rows: int = 2           # median: within this many rows of the point

    def __post_init__(self) -> None:
        checks = [
            (self.variant in VARIANTS, "variant", "'paper' or 'joint'"),
            (self.initial in INITIALS, "initial", "'auto', 'radiosity' or 'local'"),
            (self.photons >= 1000, "photons", "an integer >= 1000"),
            (1 <= self.max_reflections <= 10, "max_reflections", "an integer 1..10"),
            (self.column_bins >= 0, "column_bins", "an integer >= 0 (0: one per column)"),
            (self.radius > 0, "radius", "> 0 (metres)"),
            (-1 <= self.cos_compat < 1, "cos_compat", "in [-1, 1)"),
            (self.open_rays >= 1, "open_rays", "an integer >= 1"),
            (self.area_samples >= 4, "area_samples", "an integer >= 4"),
            (self.gather_stride >= 0, "gather_stride", "an integer >= 0 (0: automatic)"),
            (self.depth_jump >= 0, "depth_jump", ">= 0 (0: the rig's mesh.depth_jump)"),
            (self.straight_jump > 0, "straight_jump", "> 0 (metres)"),
            (0 <= self.straight_turn_deg < 90, "straight_turn_deg", "in [0, 90) degrees (0: off)"),
            (self.gap_cap >= 1, "gap_cap", ">= 1 (1: no gap correction)"),
            (self.max_iterations >= 1, "max_iterations", "an integer >= 1"),
            (self.sigma_step > 0, "sigma_step", "> 0"),
            (self.joint_iterations >= 1, "joint_iterations", "an integer >= 1"),
            (self.tolerance >= 0, "tolerance", ">= 0"),
            (0 < self.max_indirect_share <= 1, "max_indirect_share", "in (0, 1]"),
            (0 <= self.min_indirect_share < 1, "min_indirect_share", "in [0, 1)"),
            (self.rho_d_max > 0, "rho_d_max", "> 0"),
            (self.row_min_sources >= 1, "row_min_sources", "an integer >= 1"),
            (self.lobe_fill in LOBE_FILLS, "lobe_fill", "'median', 'row', 'material' or 'hybrid'"),
            (isinstance(self.materials, int) and self.materials >= 1, "materials", "an integer >= 1"),
            (self.lobe_fill_nearest >= 1, "lobe_fill_nearest", "an integer >= 1"),
            (self.lobe_fill_rows >= 0, "lobe_fill_rows", "an integer >= 0"),
        ]
        check_values(self, "photon", checks, PhotonConfigError)

    def stride_for(self, n_cols: int) -> int:
        """Gather stride for a scan of n_cols columns (gather_stride, or n_cols // 128 when 0)."""
        return self.gather_stride if self.gather_stride > 0 else max(1, n_cols // 128)

    def bins_for(self, n_cols: int) -> int:
        """Lamp-angle bins for a scan of n_cols columns (column_bins, or n_cols when 0 or more than n_cols)."""
        return n_cols if self.column_bins == 0 or self.column_bins >= n_cols else self.column_bins

    @property
    def iteration_limit(self) -> int:
        """The most iterations the variant runs after iteration 0 (the initial values)."""
        return self.max_iterations if self.variant == "paper" else self.joint_iterations

    def photon_map(self, n_cols: int) -> PhotonMapConfig:
        """The forward model's knobs for a scan of n_cols columns (bins_for, stride_for)."""
        return PhotonMapConfig(photons=self.photons, bins=self.bins_for(n_cols), max_reflections=self.max_reflections,
                               radius=self.radius, cos_compat=self.cos_compat, open_rays=self.open_rays,
                               area_samples=self.area_samples, seed=self.seed, stride=self.stride_for(n_cols),
                               gap_cap=self.gap_cap)


def photon_config_from_dict(table: dict) -> PhotonConfig:
    """Build a PhotonConfig from the [photon] table; unknown keys and wrong types name the key."""
    return config_from_table(PhotonConfig, table, "photon", PhotonConfigError)


# ---------------------------------------------------------------- the model of one observation (eq. 13)


@dataclass(frozen=True)
class Incoming:
    """The incoming indirect light of every observation under one reflectance (one render)."""

    powers: np.ndarray   # [M, 3] photon powers
    e: np.ndarray        # [P, N, 3] indirect irradiance


def render_incoming(model: PhotonModel, params: Params) -> Incoming:
    """Re-weight the stored photons by the reflectance and gather their irradiance (eqs. 12, 13); no ray."""
    powers = model_powers(model, params)
    return Incoming(powers, indirect_irradiance(model.gather, powers))


def specular_in(model: PhotonModel, inc: Incoming, sigma: np.ndarray) -> np.ndarray:
    """S(sigma) [P, N, 3]: the incoming indirect light weighted by each point's lobe (eq. 13's K term)."""
    return specular_gather(model.gather, inc.powers, sigma)


def direct_terms(obs: Observations) -> tuple[np.ndarray, np.ndarray]:
    """D = e cos(theta_d) [P, N] on lit observations (0 elsewhere), and e [P, N] (the lamp's Y/D^2)."""
    vis = obs.visible
    e = np.where(vis, obs.irradiance.astype(np.float64), 0.0)
    return e * np.maximum(obs.cos_d.astype(np.float64), 0.0), e


def predict(obs: Observations, d: np.ndarray, e_lamp: np.ndarray, e_ind: np.ndarray, s_ind: np.ndarray,
            params: Params) -> np.ndarray:
    """Eq. 13 with the exact direct term: i_hat [P, N, 3] for every observation."""
    rho_d, rho_s, sigma = params
    cv = np.where(obs.cos_v > 1e-6, obs.cos_v, np.inf)
    spec = e_lamp * lobe(obs.theta_r.astype(np.float64), np.maximum(sigma, 1e-6)[None])
    return (rho_d[None] / np.pi * (d[..., None] + e_ind)
            + rho_s[None] * (spec[..., None] + s_ind) / cv[None, :, None])


def point_errors(radiance: np.ndarray, pred: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Eq. 14 per point [N]: sum over the masked observations and RGB of (i - i_hat)^2."""
    return np.sum(np.where(mask[..., None], (radiance - pred) ** 2, 0.0), axis=(0, 2))


def row_fill(values: np.ndarray, source: np.ndarray, pixels: np.ndarray, shape: tuple[int, int],
             min_sources: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Paper 5.4: points without an estimate take the linear interpolation along their row of the cylindrical
    image (wrapping in phi) between the source points; values [N, K], source [N] bool -> values, filled [N].
    A row with fewer than min_sources sources is left as it is (one odd estimate would set the whole row)."""
    n_rows, n_cols = shape
    out = np.array(values, np.float64)
    filled = np.zeros(len(values), bool)
    rows, cols = pixels // n_cols, pixels % n_cols
    for r in np.unique(rows[~source]):
        here = rows == r
        src, tgt = here & source, here & ~source
        if src.sum() < max(1, min_sources):
            continue
        for k in range(out.shape[1]):
            out[tgt, k] = np.interp(cols[tgt], cols[src], out[src, k], period=n_cols)
        filled |= tgt
    return out, filled


def neighbour_fill(values: np.ndarray, source: np.ndarray, pixels: np.ndarray, shape: tuple[int, int],
                   min_sources: int = 1, nearest: int = 8, rows: int = 2, *, grow: bool = True
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Beyond 5.4: points without an estimate take the median of the `nearest` source points within `rows` rows
    of theirs (grid distance, wrapping in phi), channel by channel; values [N, K], source [N] bool -> values,
    filled [N]. Robust where 5.4's interpolation copies the two nearest single estimates: a window that holds
    fewer than `nearest` sources grows by `rows` rows a side until it does (a median of two or three lobes is
    one odd lobe: the duck's row 32 took a 0.5 rad lobe from the three in its window), and a window with fewer
    than min_sources sources even then is left as it is (grow False: the window stays at `rows`)."""
    n_rows, n_cols = shape
    out = np.array(values, np.float64)
    filled = np.zeros(len(values), bool)
    r_of, c_of = pixels // n_cols, pixels % n_cols
    for r in np.unique(r_of[~source]):
        tgt = np.nonzero((r_of == r) & ~source)[0]
        reach = rows
        src = np.nonzero(source & (np.abs(r_of - r) <= reach))[0]
        while grow and len(src) < nearest and reach < n_rows:
            reach += max(rows, 1)
            src = np.nonzero(source & (np.abs(r_of - r) <= reach))[0]
        if len(src) < max(1, min_sources):
            continue
        dc = np.abs(c_of[tgt][:, None] - c_of[src][None])
        dist = np.hypot(np.minimum(dc, n_cols - dc), (r_of[src] - r)[None])
        k = min(nearest, len(src))
        near = np.argpartition(dist, k - 1, axis=1)[:, :k]
        out[tgt] = np.median(values[src][near], axis=1)
        filled[tgt] = True
    return out, filled


def fill_lobes(spec: np.ndarray, source: np.ndarray, pixels: np.ndarray, shape: tuple[int, int],
               cfg: PhotonConfig, albedo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The lobes [N, 4] (rho_s RGB, sigma) of the points without a measured one, by cfg.lobe_fill: "row" (the
    paper's 5.4 interpolation along the row), "median" (neighbour_fill), "material" (the median measured lobe
    of the point's cluster of albedo [N, 3], as methods I and II) or "hybrid" (the neighbours' median where
    lobe_fill_rows rows hold lobe_fill_nearest of them, the material's elsewhere); -> values, filled [N]."""
    if cfg.lobe_fill in ("material", "hybrid"):
        values, has = material_values(spec, source, albedo_clusters(albedo, source, cfg.materials))
        filled = ~source & has
        out = np.where(filled[:, None], values, spec)
        if cfg.lobe_fill == "hybrid":       # the neighbours' median where enough of them are near
            near, near_filled = neighbour_fill(spec, source, pixels, shape, cfg.lobe_fill_nearest,
                                               cfg.lobe_fill_nearest, cfg.lobe_fill_rows, grow=False)
            out = np.where(near_filled[:, None], near, out)
            filled = filled | near_filled
        return out, filled
    if cfg.lobe_fill == "row":
        return row_fill(spec, source, pixels, shape, cfg.row_min_sources)
    return neighbour_fill(spec, source, pixels, shape, cfg.row_min_sources, cfg.lobe_fill_nearest,
                          cfg.lobe_fill_rows)


def confident_normals(obs: Observations) -> np.ndarray:
    """[N] points whose normal confidence is at least NormalConfig's low_confidence (all where not estimated)."""
    if obs.normal_confidence is None:
        return np.ones(len(obs.pixels), bool)
    return obs.normal_confidence >= NormalConfig().low_confidence


def lobe_prior(params: Params, measured: np.ndarray, pixels: np.ndarray, shape: tuple[int, int],
               cfg: PhotonConfig) -> tuple[np.ndarray, np.ndarray]:
    """rho_s [N, 3] and sigma [N] where the lobe is measured, the fill of those elsewhere (fill_lobes); where too
    few lobes are measured nearby, the given lobes (the initial method's 3.2 fill) stay."""
    spec = np.concatenate([params[1], params[2][:, None]], axis=1)
    out, _ = fill_lobes(spec, measured, pixels, shape, cfg, params[0])
    return out[:, :3], out[:, 3]


def starting_params(initial: Params, spec_ok: np.ndarray, pixels: np.ndarray, shape: tuple[int, int],
                    cfg: PhotonConfig) -> Params:
    """Both solvers' start: the initial method's rho_d (finite, clipped to rho_d_max) and lobe_prior's lobes from
    the lobes it measured (spec_ok [N]); also the photons' bounce proposal, so that it has a lobe wherever the
    solvers will."""
    params = tuple(np.array(p, np.float64) for p in initial)
    params = (np.clip(np.nan_to_num(params[0]), 0.0, cfg.rho_d_max), *params[1:])
    if spec_ok.any():
        params = (params[0], *lobe_prior(params, spec_ok, pixels, shape, cfg))
    return params


# ---------------------------------------------------------------- the paper's iteration (Fig. 19)


def diffuse_step(radiance: np.ndarray, d: np.ndarray, e_ind: np.ndarray, mask: np.ndarray,
                 rho_d: np.ndarray, rho_d_max: float) -> np.ndarray:
    """(a): rho_d minimising eq. 14 on the masked (T_diff) observations with the specular term ignored [N, 3].

    i = rho_d/pi (D + E) per channel: rho_d = pi sum i (D+E) / sum (D+E)^2; points without one keep rho_d.
    """
    g = np.where(mask[..., None], d[..., None] + e_ind, 0.0)
    num = np.sum(g * radiance, axis=0)
    den = np.sum(g * g, axis=0)
    new = np.pi * num / np.where(den > 0, den, 1.0)
    return np.where(den > 0, np.clip(new, 0.0, rho_d_max), rho_d)


def specular_step(obs: Observations, radiance: np.ndarray, d: np.ndarray, e_lamp: np.ndarray, e_ind: np.ndarray,
                  s_of: Callable[[np.ndarray], np.ndarray], mask: np.ndarray, params: Params, step: float,
                  sigma_min: float) -> tuple[np.ndarray, np.ndarray]:
    """(b): move rho_s (all channels) or sigma by +-step, whichever lowers eq. 14 on the masked (T_both)
    observations most; the best move is always taken (the paper's rule), points without one keep theirs."""
    rho_d, rho_s, sigma = params
    has = mask.any(axis=0)
    cands = [(np.maximum(rho_s + step, 0.0), sigma), (np.maximum(rho_s - step, 0.0), sigma),
             (rho_s, sigma + step), (rho_s, np.maximum(sigma - step, sigma_min))]
    s_cache: dict[int, np.ndarray] = {}
    errs = []
    for k, (rs, sg) in enumerate(cands):
        key = 0 if k < 2 else k - 1
        if key not in s_cache:
            s_cache[key] = s_of(sg)
        errs.append(point_errors(radiance, predict(obs, d, e_lamp, e_ind, s_cache[key], (rho_d, rs, sg)), mask))
    best = np.argmin(np.stack(errs), axis=0)
    new_rs = np.choose(best[:, None], [c[0] for c in cands])
    new_sg = np.choose(best, [np.broadcast_to(c[1], sigma.shape) for c in cands])
    return np.where(has[:, None], new_rs, rho_s), np.where(has, new_sg, sigma)


# ---------------------------------------------------------------- the joint solver


def sigma_nodes(local: LocalConfig, count: int = 10) -> np.ndarray:
    """Log-spaced sigma values [K] over method I's search range at which S(sigma) is gathered and interpolated."""
    return np.geomspace(local.sigma_min, local.sigma_max, count)


def interpolate_s(s_nodes: np.ndarray, nodes: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """S(sigma) [P, N, 3] for per-point sigma [N], linear in log(sigma) between the gathered nodes [K, P, N, 3]."""
    ln = np.log(nodes)
    if np.all(sigma == sigma[0]):
        ls0 = math.log(min(max(float(sigma[0]), nodes[0]), nodes[-1]))
        k0 = min(max(int(np.searchsorted(ln, ls0, side="right")) - 1, 0), len(nodes) - 2)
        t0 = (ls0 - ln[k0]) / (ln[k0 + 1] - ln[k0])
        return (1 - t0) * s_nodes[k0] + t0 * s_nodes[k0 + 1]
    ls = np.log(np.clip(sigma, nodes[0], nodes[-1]))
    k = np.clip(np.searchsorted(ln, ls, side="right") - 1, 0, len(nodes) - 2)
    t = ((ls - ln[k]) / (ln[k + 1] - ln[k]))[None, :, None]
    idx = np.arange(len(sigma))
    return (1 - t) * s_nodes[k, :, idx].transpose(1, 0, 2) + t * s_nodes[k + 1, :, idx].transpose(1, 0, 2)


@dataclass(frozen=True)
class FitTerms:
    """The sigma-independent parts of one outer iteration's weighted least-squares problem (eq. 14)."""

    w: np.ndarray         # [P, N, 1] sensor-noise weights (0 where unusable)
    y: np.ndarray         # [P, N, 3] observed radiance
    a: np.ndarray         # [P, N, 3] diffuse basis D + E
    a11: np.ndarray       # [N, 3]
    b1: np.ndarray        # [N, 3]
    yy: np.ndarray        # [N]
    spec_direct: np.ndarray   # [P, N] e where usable (the direct lobe's scale)
    theta_r: np.ndarray   # [P, N]
    cv: np.ndarray        # [1, N, 1] cos(theta_v), inf where not seen
    usable: np.ndarray    # [P, N]
    s_nodes: np.ndarray   # [K, P, N, 3] S at the sigma nodes
    nodes: np.ndarray     # [K]


def fit_terms(radiance: np.ndarray, usable: np.ndarray, sensor: SensorConfig, obs: Observations, d: np.ndarray,
              e_lamp: np.ndarray, e_ind: np.ndarray, s_nodes: np.ndarray, nodes: np.ndarray) -> FitTerms:
    """Weights (method I's sensor-noise model), bases and sums of the fit with the incoming light held fixed."""
    w = noise_weights(radiance, usable, sensor)
    y = np.where(usable[..., None], radiance, 0.0)
    a = np.where(usable[..., None], d[..., None] + e_ind, 0.0)
    return FitTerms(w, y, a, np.sum(w * a * a, axis=0), np.sum(w * a * y, axis=0), np.sum(w * y * y, axis=(0, 2)),
                    np.where(usable, e_lamp, 0.0), obs.theta_r.astype(np.float64),
                    np.where(obs.cos_v > 1e-6, obs.cos_v, np.inf)[None, :, None], usable, s_nodes, nodes)


def specular_basis(t: FitTerms, sigma: np.ndarray, s_ind: np.ndarray | None = None) -> np.ndarray:
    """G [P, N, 3] = (e lobe(theta_r, sigma) + S(sigma)) / cos(theta_v) on usable observations (rho_s's basis);
    S interpolated between the nodes unless given (s_ind, gathered at sigma itself)."""
    s_ind = interpolate_s(t.s_nodes, t.nodes, sigma) if s_ind is None else s_ind
    g = (t.spec_direct * lobe(t.theta_r, sigma[None]))[..., None] + s_ind
    return np.where(t.usable[..., None], g / t.cv, 0.0)


def lobe_sd(t: FitTerms, kd: np.ndarray, ks: np.ndarray, sigma: np.ndarray, h: float = 0.05
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gauss-Newton sd of sigma, of the mean rho_s and of the mean rho_d/pi [N] from the Fisher matrix of
    (rho_d/pi scale, rho_s scale, sigma), the channels keeping their ratios (method I's test of whether the data
    determine a lobe, and tell it from the diffuse term)."""
    g = specular_basis(t, sigma)
    dg = (specular_basis(t, sigma * (1 + h)) - specular_basis(t, sigma * (1 - h))) / (2 * h * sigma)[None, :, None]

    def ratio(x: np.ndarray) -> np.ndarray:
        m = x.mean(axis=1)
        return np.where(m[:, None] > 0, x / np.where(m > 0, m, 1.0)[:, None], 1.0)[None]

    cols = [t.a * ratio(kd), g * ratio(ks), ks[None] * dg]
    fisher = np.empty((len(sigma), 3, 3))
    for i in range(3):
        for j in range(3):
            fisher[:, i, j] = np.sum(t.w * cols[i] * cols[j], axis=(0, 2))
    fisher += np.eye(3) * 1e-12 * np.trace(fisher, axis1=1, axis2=2)[:, None, None]
    cov = np.linalg.pinv(fisher)
    return tuple(np.where(cov[:, i, i] >= 0, np.sqrt(np.abs(cov[:, i, i])), np.inf) for i in (2, 1, 0))


def fit_at_sigma(t: FitTerms, sigma: np.ndarray, rho_s_max: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For per-point sigma [N]: weighted eq. 14 [N] and the non-negative rho_d/pi, rho_s [N, 3] minimising it.

    i = kd (D + E) + ks (e lobe(sigma) + S(sigma)) / cos(theta_v) is linear per channel at fixed sigma: method
    I's non-negative 2x2 solve (estimation/local.py) gives kd and ks.
    """
    g = specular_basis(t, sigma)
    a12, a22, b2 = np.sum(t.w * t.a * g, axis=0), np.sum(t.w * g * g, axis=0), np.sum(t.w * g * t.y, axis=0)
    x1, x2 = nnls2(t.a11, a12, a22, t.b1, b2, rho_s_max)
    quad = t.a11 * x1**2 + 2 * a12 * x1 * x2 + a22 * x2**2
    return t.yy - np.sum(2 * (x1 * t.b1 + x2 * b2) - quad, axis=1), x1, x2


@dataclass(frozen=True)
class JointFit:
    """The per-point fit of eq. 14 with the incoming indirect light held fixed."""

    kd: np.ndarray            # [N, 3] rho_d / pi
    ks: np.ndarray            # [N, 3] rho_s
    sigma: np.ndarray         # [N]
    kd_diffuse: np.ndarray    # [N, 3] rho_d / pi of the diffuse-only model
    chi2: np.ndarray          # [N] weighted eq. 14 of the full model
    chi2_diffuse: np.ndarray  # [N] of the diffuse-only model
    n_obs: np.ndarray         # [N]


def subset_terms(t: FitTerms, idx: np.ndarray) -> FitTerms:
    """The fit terms of the points idx only."""
    return FitTerms(t.w[:, idx], t.y[:, idx], t.a[:, idx], t.a11[idx], t.b1[idx], t.yy[idx], t.spec_direct[:, idx],
                    t.theta_r[:, idx], t.cv[:, idx], t.usable[:, idx], t.s_nodes[:, :, idx], t.nodes)


def profile_fit(t: FitTerms, local: LocalConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """sigma [N] minimising the profiled eq. 14 on method I's grid, refined by golden-section steps on log(sigma)
    (as estimation/local.py's robust fit, with the indirect light in the bases); and chi^2, kd, ks there."""
    n = t.yy.shape[0]

    def profile(sig: np.ndarray) -> np.ndarray:
        return fit_at_sigma(t, sig, local.rho_s_max)[0]

    grid = np.geomspace(local.sigma_min, local.sigma_max, local.sigma_grid)
    res = np.stack([profile(np.full(n, sg)) for sg in grid])
    k = np.argmin(res, axis=0)
    lo, hi = np.log(grid[np.maximum(k - 1, 0)]), np.log(grid[np.minimum(k + 1, len(grid) - 1)])
    invphi = (math.sqrt(5) - 1) / 2
    c, dd = hi - invphi * (hi - lo), lo + invphi * (hi - lo)
    fc, fd = profile(np.exp(c)), profile(np.exp(dd))
    for _ in range(local.refine_steps):
        left = fc < fd
        hi, lo = np.where(left, dd, hi), np.where(left, lo, c)
        d_new, c_new = np.where(left, c, lo + invphi * (hi - lo)), np.where(left, hi - invphi * (hi - lo), dd)
        f_new = profile(np.exp(np.where(left, c_new, d_new)))
        fc, fd = np.where(left, f_new, fd), np.where(left, fc, f_new)
        c, dd = c_new, d_new
    sigma = np.exp((lo + hi) / 2)
    sigma = np.where(profile(sigma) <= res[k, np.arange(n)], sigma, grid[k])
    chi2, kd, ks = fit_at_sigma(t, sigma, local.rho_s_max)
    return sigma, chi2, kd, ks


def joint_fit(t: FitTerms, local: LocalConfig, lobe_points: np.ndarray) -> JointFit:
    """Weighted least squares of eq. 14 per point: (rho_d, rho_s, sigma) at lobe_points [N] bool (those that can
    show a lobe), the diffuse-only model everywhere (the decision uses it where no lobe is kept)."""
    n = t.yy.shape[0]
    kd0 = np.maximum(t.b1, 0.0) / np.where(t.a11 > 0, t.a11, 1.0)
    chi2_0 = t.yy - np.sum(2 * kd0 * t.b1 - t.a11 * kd0**2, axis=1)
    sigma, chi2, kd, ks = np.full(n, local.sigma_default), chi2_0.copy(), kd0.copy(), np.zeros_like(kd0)
    idx = np.nonzero(lobe_points)[0]
    if len(idx):
        sigma[idx], chi2[idx], kd[idx], ks[idx] = profile_fit(subset_terms(t, idx), local)
    return JointFit(kd, ks, sigma, kd0, chi2, chi2_0, t.usable.sum(axis=0))


def diffuse_given_lobe(t: FitTerms, rho_s: np.ndarray, sigma: np.ndarray, s_ind: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """rho_d/pi [N, 3] (>= 0) minimising the weighted eq. 14 with the lobe (rho_s, sigma) fixed, and that chi^2;
    s_ind [P, N, 3]: S gathered at that sigma."""
    g = specular_basis(t, sigma, s_ind)
    kd = np.maximum(np.sum(t.w * t.a * (t.y - rho_s[None] * g), axis=0), 0.0) / np.where(t.a11 > 0, t.a11, 1.0)
    r = t.y - kd[None] * t.a - rho_s[None] * g
    return kd, np.sum(t.w * r * r, axis=(0, 2))


@dataclass(frozen=True)
class JointDecision:
    """What the joint fit keeps per point, with states and notes."""

    params: Params
    diffuse_state: np.ndarray
    specular_state: np.ndarray
    notes: np.ndarray
    lobe_measured: np.ndarray   # [N] the point's own observations determine its lobe


def joint_decision(fit: JointFit, t: FitTerms, obs: Observations, local: LocalConfig,
                   current: tuple[np.ndarray, np.ndarray], pixels: np.ndarray, shape: tuple[int, int],
                   cfg: PhotonConfig, s_of: Callable[[np.ndarray], np.ndarray]) -> JointDecision:
    """Method I's rules on the joint fit: a lobe is kept when it lowers chi^2 by more than lobe_chi2 (times the
    fit's reduced chi^2 where that is above 1), the data determine it (predicted sd of sigma and rho_s below
    max_rel_sd_sigma of their values) and the point has a usable T_both observation (the lobe itself is seen, as
    the paper requires); misfits are flagged.

    Where no lobe is measured, the point takes the fill of the kept lobes (fill_lobes; paper 5.4) unless that
    explains its observations worse than its `current` lobe by more than lobe_chi2, and only rho_d is fitted with
    that lobe and its interreflection held fixed: a lobe seen only in interreflection cannot be told from albedo by
    the point's own observations (the glossy fold: no T_both observation there), but the interpolated lobe
    predicts its glint. Those fits with a fixed lobe take S gathered at the lobe's own sigma (s_of), not the
    nodes' interpolation (linear in log sigma, it was off by 1-2 % of rho_d at the glossy fold).
    A near-mirror observation without a detected lobe means rho_s = 0 (method I's rule).
    """
    usable = t.usable
    gain = fit.chi2_diffuse - fit.chi2
    measured = (usable & (obs.cls == T_BOTH)).any(axis=0)
    sane = (fit.ks.sum(axis=1) > 0) & (fit.n_obs >= 3) & (fit.ks.max(axis=1) < local.rho_s_max)
    sd_sigma, sd_ks, sd_kd = (np.full(len(gain), np.inf) for _ in range(3))
    idx = np.nonzero(measured & sane)[0]
    if len(idx):
        sd_sigma[idx], sd_ks[idx], sd_kd[idx] = lobe_sd(subset_terms(t, idx), fit.kd[idx], fit.ks[idx],
                                                        fit.sigma[idx])
    rel = local.max_rel_sd_sigma
    # a lobe so broad that the data cannot tell it from the diffuse term (rho_d's sd above max_rel_sd_rho_d of
    # rho_d, method I's rule) is not kept: it would trade albedo for gloss
    determined = ((sd_sigma < rel * fit.sigma) & (sd_ks < rel * fit.ks.mean(axis=1))
                  & (sd_kd < local.max_rel_sd_rho_d * fit.kd.mean(axis=1)))
    inside = (fit.sigma > local.sigma_min * 1.001) & (fit.sigma < local.sigma_max * 0.999)   # not at a search bound
    # the gain must beat lobe_chi2 in units of the fit's own reduced chi^2 where that exceeds 1 (the residuals
    # are then model error, not sensor noise, and a broad lobe that absorbs some of it takes albedo with it;
    # measured on the duck: such lobes gain 10 reduced-chi^2 units at the median, lobes of the truth's width 1200)
    reduced = fit.chi2 / np.maximum(3 * fit.n_obs - 7, 1)
    kept = (gain > local.lobe_chi2 * np.maximum(reduced, 1.0)) & sane & measured & determined & inside
    near_mirror = np.where(usable, obs.theta_r, np.inf).min(axis=0) <= math.radians(local.detect_theta_deg)
    no_lobe = ~kept & (fit.n_obs >= 2) & near_mirror
    source = kept | no_lobe
    spec = np.concatenate([fit.ks, fit.sigma[:, None]], axis=1)
    # a lobe measured where the normal is unsure (normals.py) stays the point's own but does not spread: one odd
    # lobe there sets the fill of every unmeasured neighbour in its rows
    albedo = np.pi * np.where(kept[:, None], fit.kd, fit.kd_diffuse)
    interp, filled = fill_lobes(spec, kept & confident_normals(obs), pixels, shape, cfg, albedo)
    kd_c, chi2_c = diffuse_given_lobe(t, current[0], current[1], s_of(current[1]))
    sg_f = np.where(filled, interp[:, 3], current[1])
    kd_r, chi2_r = diffuse_given_lobe(t, np.where(filled[:, None], interp[:, :3], current[0]), sg_f, s_of(sg_f))
    use_row = filled & (chi2_r < chi2_c + local.lobe_chi2)
    rs_p = np.where(use_row[:, None], interp[:, :3], current[0])
    sg_p = np.where(use_row, interp[:, 3], current[1])
    kd_p, chi2_p = np.where(use_row[:, None], kd_r, kd_c), np.where(use_row, chi2_r, chi2_c)
    kd = np.where(kept[:, None], fit.kd, np.where(no_lobe[:, None], fit.kd_diffuse, kd_p))
    rho_s = np.where(kept[:, None], fit.ks, np.where(no_lobe[:, None], 0.0, rs_p))
    sigma = np.where(kept, fit.sigma, np.where(no_lobe, local.sigma_default, sg_p))
    chi2 = np.where(kept, fit.chi2, np.where(no_lobe, fit.chi2_diffuse, chi2_p))
    dof = 3 * fit.n_obs - np.where(kept, 7, 3)
    misfit = (dof > 0) & (chi2 > local.max_reduced_chi2 * np.maximum(dof, 1))
    # unlike method I, a misfit keeps its estimate, flagged NOTE_MISFIT: with the interreflection modelled, what
    # is left is mostly unscanned surface and noise, and the fit is still the best value the point has
    d_state = np.where(fit.n_obs >= 1, ESTIMATED, NOT_ESTIMABLE).astype(np.uint32)
    s_state = np.where(source, ESTIMATED, NOT_ESTIMABLE).astype(np.uint32)
    notes = np.where(no_lobe, NOTE_SPECULAR_NOT_DETECTED, 0) | np.where(misfit, NOTE_MISFIT, 0)
    return JointDecision((np.pi * kd, rho_s, sigma), d_state, s_state, notes.astype(np.uint32), source)


# ---------------------------------------------------------------- the estimation loop


@dataclass
class PhotonResult:
    """Per-point estimates, what they are based on, and the iteration record."""

    rho_d: np.ndarray
    rho_s: np.ndarray
    sigma: np.ndarray
    diffuse_state: np.ndarray
    specular_state: np.ndarray
    notes: np.ndarray
    iterations: list[dict]
    best_iteration: np.ndarray      # [N] iteration each point's estimate comes from
    indirect_share: np.ndarray      # [N] share of the point's observed light that is indirect (final estimate)


def observation_masks(obs: Observations, images: np.ndarray, sensor: SensorConfig,
                      cos_min: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Usable observations [P, N] (method I's rule), and among them the T_diff and the T_both ones."""
    usable = usable_observations(obs, images, sensor, cos_min)
    return usable, usable & (obs.cls == T_DIFF), usable & (obs.cls == T_BOTH)


@dataclass(frozen=True)
class Rendered:
    """One forward render of every observation under a reflectance, and its eq. 14 per point."""

    params: Params
    incoming: Incoming
    s_now: np.ndarray     # [P, N, 3] S at the points' own sigma
    err: np.ndarray       # [N] eq. 14 over the usable observations
    chi2: np.ndarray      # [N] eq. 14 weighted by the sensor noise (the joint solver's objective)

    @property
    def total(self) -> float:
        """Eq. 14 summed over all points."""
        return float(self.err.sum())

    @property
    def total_chi2(self) -> float:
        """The noise-weighted eq. 14 summed over all points."""
        return float(self.chi2.sum())


def noise_weights(radiance: np.ndarray, usable: np.ndarray, sensor: SensorConfig) -> np.ndarray:
    """[P, N, 1] 1/variance of each usable observation (method I's sensor-noise model), 0 elsewhere."""
    return np.where(usable, 1.0 / np.maximum(radiance_sd(radiance, sensor).mean(axis=-1) ** 2, 1e-30), 0.0)[..., None]


def render_and_score(model: PhotonModel, obs: Observations, radiance: np.ndarray, usable: np.ndarray,
                     d: np.ndarray, e_lamp: np.ndarray, params: Params, w: np.ndarray) -> Rendered:
    """Re-weight the photons for params, predict every observation (eq. 13) and score it (eq. 14, and weighted)."""
    inc = render_incoming(model, params)
    s_now = specular_in(model, inc, params[2])
    r2 = np.where(usable[..., None], (radiance - predict(obs, d, e_lamp, inc.e, s_now, params)) ** 2, 0.0)
    return Rendered(params, inc, s_now, r2.sum(axis=(0, 2)), (w * r2).sum(axis=(0, 2)))


def gathered_s(model: PhotonModel, cur: Rendered, quiet: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """S(sigma) [P, N, 3] gathered at per-point sigma under the current render (its own S where sigma is its
    sigma), 0 at the quiet points (as the sigma nodes)."""
    s_x = cur.s_now if np.array_equal(sigma, cur.params[2]) else specular_in(model, cur.incoming, sigma)
    return np.where(quiet[None, :, None], 0.0, s_x)


def blend(a: Params, b: Params, h: float) -> Params:
    """a + h (b - a), parameter by parameter (h = 1: b)."""
    return tuple(x + h * (y - x) for x, y in zip(a, b, strict=True))


@dataclass(frozen=True)
class Problem:
    """What both solvers share: the usable observations' radiance and masks, the direct terms, the sensor-noise
    weights, and the photon model that renders their indirect light."""

    obs: Observations
    model: PhotonModel
    sensor: SensorConfig
    radiance: np.ndarray   # [P, N, 3] radiance of the usable observations, 0 elsewhere
    usable: np.ndarray     # [P, N] method I's rule
    tdiff: np.ndarray      # [P, N] the usable T_diff observations
    tboth: np.ndarray      # [P, N] the usable T_both observations
    d: np.ndarray          # [P, N] D = e cos(theta_d)
    e_lamp: np.ndarray     # [P, N] e = Y/D^2
    w: np.ndarray          # [P, N, 1] 1/variance of each usable observation

    def score(self, params: Params) -> Rendered:
        """Render params and score them (eqs. 13, 14; render_and_score)."""
        return render_and_score(self.model, self.obs, self.radiance, self.usable, self.d, self.e_lamp, params,
                                self.w)


def photon_problem(obs: Observations, images: np.ndarray, sensor: SensorConfig, model: PhotonModel,
                   local: LocalConfig) -> Problem:
    """Eq. 14's data for both solvers: the usable observations' radiance, masks, direct terms and noise weights."""
    radiance = to_radiance(images, sensor)
    usable, tdiff, tboth = observation_masks(obs, images, sensor, local.cos_min)
    radiance = np.where(usable[..., None], radiance, 0.0)
    d, e_lamp = direct_terms(obs)
    return Problem(obs, model, sensor, radiance, usable, tdiff, tboth, d, e_lamp,
                   noise_weights(radiance, usable, sensor))


@dataclass
class IterationLog:
    """The iteration record (eq. 14 and elapsed time per iteration, Fig. 24) and each point's kept iterate."""

    best: Params                 # each point's iterate with its smallest eq. 14 so far
    best_err: np.ndarray         # [N] its eq. 14
    best_it: np.ndarray          # [N] its iteration
    total_sq: float              # sum of the squared radiance: the relative error's scale
    t0: float                    # clock value the elapsed times count from
    clock: Callable[[], float]
    on_iteration: Callable[[int, float, float], None] | None
    iterations: list[dict] = field(default_factory=list)

    def record(self, k: int, r: Rendered) -> None:
        """Keep r at the points where it lowers eq. 14, log iteration k, and call on_iteration."""
        better = r.err < self.best_err
        for bx, px in zip(self.best, r.params, strict=True):
            bx[better] = px[better]
        self.best_err = np.where(better, r.err, self.best_err)
        self.best_it[better] = k
        self.iterations.append({"iteration": k, "error": math.sqrt(r.total / self.total_sq), "eq14": r.total,
                                "chi2": r.total_chi2, "elapsed_s": round(self.clock() - self.t0, 4)})
        if self.on_iteration is not None:
            self.on_iteration(k, self.iterations[-1]["error"], self.iterations[-1]["elapsed_s"])

    def keep_last(self, r: Rendered) -> None:
        """Make r, the last iterate logged, every point's kept iterate."""
        self.best, self.best_err = r.params, r.err
        self.best_it[:] = self.iterations[-1]["iteration"]


def paper_iteration(prob: Problem, cur: Rendered, log: IterationLog, cfg: PhotonConfig,
                    local: LocalConfig) -> Rendered:
    """Seed paper 5.2, Fig. 19: per iteration (a) diffuse_step on T_diff, then (b) specular_step on T_both."""
    for k in range(1, cfg.iteration_limit + 1):
        p = cur.params
        rho_d = diffuse_step(prob.radiance, prob.d, cur.incoming.e, prob.tdiff, p[0], cfg.rho_d_max)
        rho_s, sigma = specular_step(prob.obs, prob.radiance, prob.d, prob.e_lamp, cur.incoming.e,
                                     partial(specular_in, prob.model, cur.incoming), prob.tboth, (rho_d, p[1], p[2]),
                                     cfg.sigma_step, local.sigma_min)
        cur = prob.score((rho_d, rho_s, sigma))
        log.record(k, cur)
    return cur


def joint_step(prob: Problem, cur: Rendered, cfg: PhotonConfig, local: LocalConfig, shape: tuple[int, int],
               lobe_points: np.ndarray, nodes: np.ndarray, node_gather: Gather) -> tuple[Params, JointDecision]:
    """Eq. 14 minimised per point in all three parameters with cur's incoming indirect light held fixed (method
    I's fit, the indirect light in the bases): the candidate and the decision it comes from."""
    p = cur.params
    n = prob.radiance.shape[1]
    s_nodes = np.stack([specular_gather(node_gather, cur.incoming.powers, np.full(n, sg))
                        for sg in nodes]).astype(np.float32)
    # where interreflection is a negligible part of the light, its photon noise would only add a free basis
    quiet = indirect_share(prob.d, cur.incoming.e, prob.usable) < cfg.min_indirect_share
    s_nodes[:, :, quiet] = 0.0
    terms = fit_terms(prob.radiance, prob.usable, prob.sensor, prob.obs, prob.d, prob.e_lamp, cur.incoming.e,
                      s_nodes, nodes)
    fit = joint_fit(terms, local, lobe_points)
    dec = joint_decision(fit, terms, prob.obs, local, (p[1], p[2]), prob.obs.pixels, shape, cfg,
                         partial(gathered_s, prob.model, cur, quiet))
    # a point no usable observation constrains keeps its albedo (as in the paper variant's step (a)): it still
    # reflects light onto the others, and the transport surface the scan missed takes its neighbours' values
    observed = (fit.n_obs > 0)[:, None]
    cand = (np.where(observed, np.clip(dec.params[0], 0.0, cfg.rho_d_max), p[0]), dec.params[1], dec.params[2])
    return cand, dec


def line_search(prob: Problem, cur: Rendered, cand: Params) -> Rendered | None:
    """The step from cur towards cand, halved twice at most, that does not raise the noise-weighted eq. 14; None
    where even the shortest raises it."""
    trial = None
    for h in (1.0, 0.5, 0.25):
        trial = prob.score(blend(cur.params, cand, h))
        if trial.total_chi2 <= cur.total_chi2:
            break
    return None if trial is None or trial.total_chi2 > cur.total_chi2 else trial


def joint_solver(prob: Problem, cur: Rendered, log: IterationLog, cfg: PhotonConfig, local: LocalConfig,
                 shape: tuple[int, int], states: tuple[np.ndarray, np.ndarray, np.ndarray], base_notes: np.ndarray,
                 ) -> tuple[Rendered, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Beyond the paper's Fig. 19: eq. 14 in all parameters together (joint_step), safeguarded (line_search), the
    indirect light re-rendered after each outer iteration; the last iterate and its states."""
    # the joint fit's sigma search needs S(sigma) at the nodes only where a lobe can be measured (a usable T_both
    # observation); the fixed-lobe fits elsewhere gather S at their own sigma (gathered_s)
    lobe_points = prob.tboth.any(axis=0)
    nodes = sigma_nodes(local)
    node_gather = restrict_gather(prob.model.gather, lobe_points)
    for k in range(1, cfg.iteration_limit + 1):
        cand, dec = joint_step(prob, cur, cfg, local, shape, lobe_points, nodes, node_gather)
        trial = line_search(prob, cur, cand)
        if trial is None:
            break   # no step lowers the weighted eq. 14: the last iterate stands
        gain = cur.total_chi2 - trial.total_chi2
        cur = trial
        states = (dec.diffuse_state, dec.specular_state, base_notes | dec.notes)
        log.record(k, cur)
        if gain <= cfg.tolerance * (cur.total_chi2 + gain):
            break
    # the joint solver lowers its objective for all points together (each point's light depends on the
    # others'), so its last iterate is kept whole; picking per point among iterates would mix estimates that
    # do not explain each other's interreflection, and where albedo and an interreflected lobe cannot be
    # told apart, pick between them at random (measured: a bimodal +-15 % rho_d at the glossy fold)
    log.keep_last(cur)
    return cur, states


def photon_result(prob: Problem, cur: Rendered, log: IterationLog, states: tuple[np.ndarray, np.ndarray, np.ndarray],
                  cfg: PhotonConfig, local: LocalConfig) -> PhotonResult:
    """The kept iterates as the result: NOTE_DIVERGED where rho_d hit rho_d_max, the light is mostly indirect
    (the last render's share) or eq. 14 is not finite; non-finite values zeroed, sigma <= 0 the default."""
    share = indirect_share(prob.d, cur.incoming.e, prob.usable)
    best = log.best
    capped = (best[0] >= cfg.rho_d_max * (1 - 1e-9)).any(axis=1)
    unreliable = capped | (share > cfg.max_indirect_share) | ~np.isfinite(log.best_err)
    d_state, s_state, notes = states
    notes = np.asarray(notes, np.uint32) | np.where(unreliable, NOTE_DIVERGED, 0).astype(np.uint32)
    rho_d, rho_s, sigma = (np.nan_to_num(x, nan=0.0, posinf=0.0) for x in best)
    sigma = np.where(sigma > 0, sigma, local.sigma_default)
    return PhotonResult(rho_d, rho_s, sigma, np.asarray(d_state, np.uint32), np.asarray(s_state, np.uint32), notes,
                        log.iterations, log.best_it, share)


def estimate_photon(
    obs: Observations, images: np.ndarray, sensor: SensorConfig, model: PhotonModel, initial: Params,
    states: tuple[np.ndarray, np.ndarray, np.ndarray], cfg: PhotonConfig, local: LocalConfig, shape: tuple[int, int],
    *, clock: Callable[[], float] = time.perf_counter, started: float | None = None,
    on_iteration: Callable[[int, float, float], None] | None = None,
) -> PhotonResult:
    """Method III on all surface points from the initial values (per point rho_d, rho_s, sigma).

    states: the initial (diffuse state, specular state, notes) per point, kept by the paper variant (it refines
    where the initial method estimated); the joint variant takes those of its own last fit (method I's rules).
    shape: (n_rows, n_cols) of the image, for the row interpolation of lobes that are not measured (paper 5.4):
    both variants start from the initial lobes interpolated so.
    The joint variant is safeguarded: a step that would raise its objective, the noise-weighted eq. 14, is halved
    (twice at most), else it stops; so that objective never increases, and its last iterate is kept whole (the
    paper variant keeps each point's best iterate).
    started: clock value the elapsed times count from (default: now).
    on_iteration(k, relative error, elapsed s): called after each iteration (k = 0: the initial values).
    """
    t0 = clock() if started is None else started
    prob = photon_problem(obs, images, sensor, model, local)
    params = starting_params(initial, np.asarray(states[1]) == ESTIMATED, obs.pixels, shape, cfg)
    cur = prob.score(params)
    log = IterationLog(tuple(x.copy() for x in params), cur.err.copy(), np.zeros(prob.radiance.shape[1], np.int64),
                       float(np.sum(prob.radiance**2)) or 1.0, t0, clock, on_iteration)
    log.record(0, cur)
    kept = tuple(np.array(x) for x in states)
    if cfg.variant == "paper":
        cur = paper_iteration(prob, cur, log, cfg, local)
    else:
        cur, kept = joint_solver(prob, cur, log, cfg, local, shape, kept, clipped_notes(obs, images, sensor))
    return photon_result(prob, cur, log, kept, cfg, local)


def clipped_notes(obs: Observations, images: np.ndarray, sensor: SensorConfig) -> np.ndarray:
    """NOTE_CLIPPED_EXCLUDED where a visible observation of the point was clipped (method I's note)."""
    return np.where(clipped_observations(obs, images, sensor), NOTE_CLIPPED_EXCLUDED, 0).astype(np.uint32)


def indirect_share(d: np.ndarray, e_ind: np.ndarray, usable: np.ndarray) -> np.ndarray:
    """[N] share of the irradiance on a point's usable observations that arrives indirectly."""
    dd = np.sum(np.where(usable, d, 0.0), axis=0)
    de = np.sum(np.where(usable[..., None], e_ind, 0.0), axis=(0,)).mean(axis=1)
    return np.where(dd + de > 0, de / np.where(dd + de > 0, dd + de, 1.0), 0.0)
