"""Method I: local Torrance-Sparrow estimation per surface point (seed paper section 3, eqs. 5-7).

Two variants, both vectorised over all points:
- `paper`: rho_d from the T_diff observation with the smallest theta_d (eq. 5); rho_s and sigma from the
  two T_both observations with the smallest theta_r, diffuse part subtracted (eq. 6), solved in closed
  form in the log domain (eq. 7). Ill-conditioned or noise-dominated pairs are not trusted.
- `robust`: a weighted nonlinear least-squares fit of (rho_d RGB, rho_s RGB, sigma) to every unshadowed,
  unclipped observation of the point (T_diff, T_both and T_none alike). For a fixed sigma the model is
  linear in rho_d and rho_s, so sigma is found by variable projection: the weighted residual is profiled
  on a log-spaced sigma grid and refined by golden-section steps, and rho_d, rho_s >= 0 come from the
  2x2 non-negative linear solve per channel at that sigma. Parameter standard deviations follow from the
  Jacobian at the solution (Gauss-Newton covariance) and decide what the data determine.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields

import numpy as np

from estimation.core.config_table import EstimationConfigError, check_values, config_from_table
from estimation.core.noise import noise_sd
from estimation.core.observe import T_BOTH, T_DIFF, Observations, select_points
from estimation.core.rig import SensorConfig
from estimation.core.states import (
    ESTIMATED,
    NOT_ESTIMABLE,
    NOTE_CLIPPED_EXCLUDED,
    NOTE_ILL_CONDITIONED,
    NOTE_MISFIT,
    NOTE_SPECULAR_NOT_DETECTED,
)

# How far above 1 a diffuse-only albedo may come out (noise) before the point counts as a model misfit.
RHO_D_SLACK = 0.05


class LocalConfigError(EstimationConfigError):
    """A [local] setting in configs/estimation.toml is invalid; the message names the key."""


@dataclass(frozen=True)
class LocalConfig:
    """Knobs of method I ([local] in configs/estimation.toml)."""

    variant: str = "robust"          # "robust" (joint weighted fit, the default) or "paper" (eqs. 5-7)
    cos_min: float = 0.05            # observations with cos(theta_d) or cos(theta_v) below this are unused
    min_dtheta2_deg2: float = 4.0    # eq. 7 needs |theta_r2^2 - theta_r1^2| >= this (deg^2), else ill-conditioned
    noise_k: float = 3.0             # a specular residual below noise_k sensor sd counts as no signal
    sigma_min: float = 0.003         # search range of sigma (rad)
    sigma_max: float = 1.2
    sigma_grid: int = 24             # profile points of the robust fit
    refine_steps: int = 20           # golden-section steps after the grid
    max_rel_sd_sigma: float = 0.5    # robust: sigma and rho_s trusted when their predicted sd / value is below this
    max_rel_sd_rho_d: float = 0.1    # robust: ... and rho_d's predicted sd / value in the full model is below this
    rho_s_max: float = 10.0          # upper bound of a believable rho_s (a lobe fitted to noise runs away otherwise)
    lobe_chi2: float = 25.0          # robust: a lobe is detected when it lowers chi^2 by more than this
    max_reduced_chi2: float = 9.0    # robust: a point whose fit leaves chi^2/dof above this is not trusted
    window: int = 5                  # W of the W x W fill window (3.2)
    sigma_default: float = 0.1       # sigma written where no specular lobe was detected (rho_s = 0 there)
    detect_theta_deg: float = 5.0    # "no lobe" (rho_s = 0) is concluded only from an observation this close
                                     # to the mirror direction; farther, an undetected lobe is not estimable
    materials: int = 4               # robust: a lobe that no neighbour gives is its material's: the median lobe
                                     # of the measured points of the same of this many albedo clusters

    def __post_init__(self) -> None:
        checks = [
            (self.variant in ("paper", "robust"), "variant", "'paper' or 'robust'"),
            (0 <= self.cos_min < 1, "cos_min", "in [0, 1)"),
            (self.min_dtheta2_deg2 >= 0, "min_dtheta2_deg2", ">= 0"),
            (self.noise_k >= 0, "noise_k", ">= 0"),
            (0 < self.sigma_min < self.sigma_max, "sigma_min/sigma_max", "0 < sigma_min < sigma_max"),
            (self.sigma_grid >= 4, "sigma_grid", ">= 4"),
            (self.refine_steps >= 0, "refine_steps", ">= 0"),
            (self.max_rel_sd_sigma > 0, "max_rel_sd_sigma", "> 0"),
            (self.max_rel_sd_rho_d > 0, "max_rel_sd_rho_d", "> 0"),
            (self.rho_s_max > 0, "rho_s_max", "> 0"),
            (self.lobe_chi2 >= 0, "lobe_chi2", ">= 0"),
            (self.max_reduced_chi2 > 0, "max_reduced_chi2", "> 0"),
            (self.window >= 1 and self.window % 2 == 1, "window", "an odd integer >= 1"),
            (self.sigma_default > 0, "sigma_default", "> 0"),
            (0 < self.detect_theta_deg < 90, "detect_theta_deg", "in (0, 90)"),
            (isinstance(self.materials, int) and self.materials >= 1, "materials", "an integer >= 1"),
        ]
        check_values(self, "local", checks, LocalConfigError)


def local_config_from_dict(table: dict) -> LocalConfig:
    """Build a LocalConfig from the [local] table; unknown keys and wrong types name the key."""
    return config_from_table(LocalConfig, table, "local", LocalConfigError)


@dataclass(frozen=True)
class LocalResult:
    """Per surface point [N] estimates and states (flags before filling)."""

    rho_d: np.ndarray         # [N, 3]
    rho_s: np.ndarray         # [N, 3]
    sigma: np.ndarray         # [N]
    diffuse_state: np.ndarray   # [N] uint32 ESTIMATED or NOT_ESTIMABLE
    specular_state: np.ndarray  # [N] uint32
    notes: np.ndarray         # [N] uint32 NOTE_* bits
    sd_sigma: np.ndarray      # [N] predicted sd of sigma (robust; NaN for the paper variant)


def radiance_sd(radiance: np.ndarray, sensor: SensorConfig) -> np.ndarray:
    """Standard deviation of a radiance measurement, from the sensor model (in radiance units)."""
    return noise_sd(np.asarray(radiance, np.float64) * sensor.gain, sensor) / sensor.gain


def usable_observations(obs: Observations, images: np.ndarray, sensor: SensorConfig, cos_min: float) -> np.ndarray:
    """[P, N] visible (eq. 2, unshadowed), finite, unclipped, not too grazing, at a grid-interior point.

    A point on the mesh border (hole, depth jump, first or last row) has a one-sided normal: it is left to
    the fill rather than trusted.
    """
    finite = np.isfinite(images).all(axis=-1)
    clipped = (np.where(finite[..., None], images, 0.0) >= sensor.saturation * (1 - 1e-6)).any(axis=-1)
    return (obs.visible & finite & ~clipped & (obs.cos_d > cos_min) & (obs.cos_v[None] > cos_min)
            & obs.interior[None])


def clipped_observations(obs: Observations, images: np.ndarray, sensor: SensorConfig) -> np.ndarray:
    """[N] a visible observation of the point was clipped at saturation (and so left out)."""
    clipped = (np.nan_to_num(images, nan=0.0, posinf=np.inf) >= sensor.saturation * (1 - 1e-6)).any(axis=-1)
    return (clipped & obs.visible).any(axis=0)


def to_radiance(images: np.ndarray, sensor: SensorConfig) -> np.ndarray:
    """Recorded values -> radiance (divide by the sensor gain)."""
    return np.asarray(images, np.float64) / sensor.gain


def diffuse_from_tdiff(obs: Observations, radiance: np.ndarray, usable: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 5: rho_d = pi I / (E cos theta_d) from the usable T_diff observation of smallest theta_d; [N,3], [N]."""
    cand = usable & (obs.cls == T_DIFF)
    score = np.where(cand, obs.cos_d, -np.inf)
    best = np.argmax(score, axis=0)
    has = cand.any(axis=0)
    n = np.arange(radiance.shape[1])
    e = obs.irradiance[best, n].astype(np.float64)
    cd = obs.cos_d[best, n].astype(np.float64)
    rho_d = np.where(has[:, None], np.pi * radiance[best, n] / np.where(has, e * cd, 1.0)[:, None], 0.0)
    return np.maximum(rho_d, 0.0), has


def diffuse_prediction(obs: Observations, rho_d: np.ndarray) -> np.ndarray:
    """E (rho_d/pi) cos theta_d for every observation, [P, N, 3] (eq. 1's diffuse term)."""
    return (obs.irradiance * np.maximum(obs.cos_d, 0.0))[..., None].astype(np.float64) * (rho_d[None] / np.pi)


def specular_two_point(
    obs: Observations, radiance: np.ndarray, rho_d: np.ndarray, usable: np.ndarray, sensor: SensorConfig,
    cfg: LocalConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Eqs. 6-7 on the two usable T_both observations of smallest theta_r: rho_s [N,3], sigma [N], state, notes."""
    n_pts = radiance.shape[1]
    cand = usable & (obs.cls == T_BOTH)
    th2 = obs.theta_r.astype(np.float64) ** 2
    p1 = np.argmin(np.where(cand, th2, np.inf), axis=0)
    # the second observation: smallest theta_r among those far enough from the first for eq. 7 to be
    # well conditioned (on a body of revolution the mirror-image lamp has exactly the same theta_r)
    min_dt2 = math.radians(1.0) ** 2 * cfg.min_dtheta2_deg2
    far = cand & (th2 - th2[p1, np.arange(n_pts)][None] >= min_dt2)
    p2 = np.argmin(np.where(far, th2, np.inf), axis=0)
    n = np.arange(n_pts)
    has2 = cand.sum(axis=0) >= 2
    has_far = far.any(axis=0)
    spec = radiance - diffuse_prediction(obs, rho_d)                     # eq. 6
    s1, s2 = spec[p1, n], spec[p2, n]                                    # [N, 3]
    sd1 = radiance_sd(radiance[p1, n], sensor).sum(axis=1)
    sd2 = radiance_sd(radiance[p2, n], sensor).sum(axis=1)
    cv = obs.cos_v
    y1 = s1 * (cv / obs.irradiance[p1, n])[:, None]                     # eq. 7 left-hand sides, per channel
    y2 = s2 * (cv / obs.irradiance[p2, n])[:, None]
    t1, t2 = obs.theta_r[p1, n].astype(np.float64), obs.theta_r[p2, n].astype(np.float64)
    sum1, sum2 = s1.sum(axis=1), s2.sum(axis=1)
    detected = has2 & (sum1 > cfg.noise_k * sd1)
    dtheta2 = t2**2 - t1**2
    well_posed = has_far & (dtheta2 >= min_dt2)
    y1s, y2s = y1.sum(axis=1), y2.sum(axis=1)
    ratio_ok = (sum2 > cfg.noise_k * sd2) & (y1s > y2s)
    good = detected & well_posed & ratio_ok
    log_ratio = np.log(np.where(good, y1s, 2.0) / np.where(good, y2s, 1.0))
    sigma = np.sqrt(np.where(good, dtheta2 / (2 * log_ratio), cfg.sigma_default**2))
    # a sigma outside the search range, or a rho_s beyond its bound, means the pair did not determine the lobe
    good &= (sigma >= cfg.sigma_min) & (sigma <= cfg.sigma_max)
    sigma = np.where(good, sigma, cfg.sigma_default)
    with np.errstate(over="ignore"):
        rho_s = np.where(good[:, None], np.maximum(y1, 0.0) * np.exp(t1**2 / (2 * sigma**2))[:, None], 0.0)
    good &= np.isfinite(rho_s).all(axis=1) & (rho_s.max(axis=1) <= cfg.rho_s_max)
    rho_s = np.where(good[:, None], rho_s, 0.0)
    sigma = np.where(good, sigma, cfg.sigma_default)
    not_detected = has2 & ~detected & (t1 <= math.radians(cfg.detect_theta_deg))
    state = np.where(good | not_detected, ESTIMATED, NOT_ESTIMABLE).astype(np.uint32)
    notes = np.where(not_detected, NOTE_SPECULAR_NOT_DETECTED, 0) | np.where(detected & ~good, NOTE_ILL_CONDITIONED, 0)
    sigma = np.where(not_detected, cfg.sigma_default, sigma)
    return rho_s, sigma, state, notes.astype(np.uint32)


def _two_point_at(obs: Observations, radiance: np.ndarray, rho_d: np.ndarray, usable: np.ndarray,
                  sensor: SensorConfig, cfg: LocalConfig, points: np.ndarray | None,
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """specular_two_point on the given points [N] bool (all when None); elsewhere its result without two T_both."""
    if points is None:
        return specular_two_point(obs, radiance, rho_d, usable, sensor, cfg)
    n = radiance.shape[1]
    rho_s, sigma = np.zeros((n, 3)), np.full(n, cfg.sigma_default)
    state, notes = np.full(n, NOT_ESTIMABLE, np.uint32), np.zeros(n, np.uint32)
    idx = np.nonzero(points)[0]
    if len(idx):
        rho_s[idx], sigma[idx], state[idx], notes[idx] = specular_two_point(
            select_points(obs, idx), radiance[:, idx], rho_d[idx], usable[:, idx], sensor, cfg)
    return rho_s, sigma, state, notes


def nnls2(a11: np.ndarray, a12: np.ndarray, a22: np.ndarray, b1: np.ndarray, b2: np.ndarray, x2_max: float
          ) -> tuple[np.ndarray, np.ndarray]:
    """Solution of the 2x2 normal equations [[a11,a12],[a12,a22]] x = b with x >= 0 and x2 <= x2_max."""
    det = a11 * a22 - a12**2
    ok = det > 1e-12 * np.maximum(a11 * a22, 1e-300)
    x1 = np.where(ok, (a22 * b1 - a12 * b2) / np.where(ok, det, 1.0), 0.0)
    x2 = np.where(ok, (a11 * b2 - a12 * b1) / np.where(ok, det, 1.0), 0.0)
    only1 = np.maximum(b1, 0.0) / np.where(a11 > 0, a11, 1.0)
    only2 = np.minimum(np.maximum(b2, 0.0) / np.where(a22 > 0, a22, 1.0), x2_max)
    bad = ~ok | (x1 < 0) | (x2 < 0)
    # on the boundary: the better of (x1, 0) and (0, x2), measured by the quadratic form
    f1 = -2 * b1 * only1 + a11 * only1**2
    f2 = -2 * b2 * only2 + a22 * only2**2
    use1 = f1 <= f2
    x1 = np.where(bad, np.where(use1, only1, 0.0), x1)
    x2 = np.where(bad, np.where(use1, 0.0, only2), x2)
    over = x2 > x2_max
    x2 = np.where(over, x2_max, x2)
    x1 = np.where(over, np.maximum(b1 - a12 * x2_max, 0.0) / np.where(a11 > 0, a11, 1.0), x1)
    return x1, x2


@dataclass(frozen=True)
class _Fixed:
    """The sigma-independent parts of the weighted least-squares problem of each point."""

    w: np.ndarray     # [P, N] weights 1/var (0 where unusable)
    wy: np.ndarray    # [P, N, 3] w * y
    a: np.ndarray     # [P, N] diffuse basis cos(theta_d)
    th2: np.ndarray   # [P, N] theta_r^2
    cv: np.ndarray    # [N] cos(theta_v)
    a11: np.ndarray   # [N] sum w a^2
    b1: np.ndarray    # [N, 3] sum w a y
    yy: np.ndarray    # [N] sum over lamps and channels of w y^2


def _profile(sigma: np.ndarray, f: _Fixed, rho_s_max: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For sigma [N]: weighted residual [N] and the non-negative rho_d/pi, rho_s [N,3] of the linear sub-problem."""
    g = np.exp(-0.5 * f.th2 / sigma[None] ** 2) / f.cv[None]            # [P, N] specular basis per unit E
    wg = f.w * g
    a12 = np.sum(wg * f.a, axis=0)[:, None]
    a22 = np.sum(wg * g, axis=0)[:, None]
    b2 = np.einsum("pn,pnc->nc", g, f.wy)
    a11 = f.a11[:, None]
    x1, x2 = nnls2(a11, a12, a22, f.b1, b2, rho_s_max)
    quad = a11 * x1**2 + 2 * a12 * x1 * x2 + a22 * x2**2
    res = f.yy - np.sum(2 * (x1 * f.b1 + x2 * b2) - quad, axis=1)
    return res, x1, x2


@dataclass(frozen=True)
class RobustFit:
    """The joint weighted fit per point."""

    kd: np.ndarray          # [N, 3] rho_d / pi
    ks: np.ndarray          # [N, 3] rho_s
    sigma: np.ndarray       # [N]
    sd_sigma: np.ndarray    # [N] predicted standard deviation of sigma
    sd_ks: np.ndarray       # [N] predicted standard deviation of sum(rho_s)
    n_obs: np.ndarray       # [N] usable observations
    kd_diffuse: np.ndarray  # [N, 3] rho_d / pi of the diffuse-only model
    lobe_gain: np.ndarray   # [N] chi^2 of the diffuse-only model minus chi^2 of the full model
    chi2: np.ndarray        # [N] chi^2 of the full model
    chi2_diffuse: np.ndarray  # [N] chi^2 of the diffuse-only model
    sd_kd: np.ndarray       # [N] predicted standard deviation of sum(rho_d / pi) in the full model


def _fixed_terms(obs: Observations, radiance: np.ndarray, usable: np.ndarray, sensor: SensorConfig) -> _Fixed:
    """The sigma-independent sums of the weighted problem (weights from the sensor noise model)."""
    e = obs.irradiance.astype(np.float64)
    y = radiance / np.where(usable, e, 1.0)[..., None]                    # radiance per unit E
    var = (radiance_sd(radiance, sensor).mean(axis=-1) / np.where(usable, e, 1.0)) ** 2
    w = np.where(usable, 1.0 / np.maximum(var, 1e-30), 0.0)
    y = np.where(usable[..., None], y, 0.0)
    a = np.maximum(obs.cos_d.astype(np.float64), 0.0)
    th = obs.theta_r.astype(np.float64)
    wy = w[..., None] * y
    return _Fixed(w=w, wy=wy, a=a, th2=th**2, cv=np.maximum(obs.cos_v, 1e-6), a11=np.sum(w * a * a, axis=0),
                  b1=np.einsum("pn,pnc->nc", a, wy), yy=np.sum(wy * y, axis=(0, 2)))


def _diffuse_only(fx: _Fixed) -> tuple[np.ndarray, np.ndarray]:
    """rho_d/pi [N, 3] (>= 0) and chi^2 [N] of the diffuse-only model."""
    a11 = fx.a11[:, None]
    kd0 = np.maximum(fx.b1, 0.0) / np.where(a11 > 0, a11, 1.0)
    return kd0, fx.yy - np.sum(2 * kd0 * fx.b1 - a11 * kd0**2, axis=1)


def diffuse_only_fit(obs: Observations, radiance: np.ndarray, usable: np.ndarray, sensor: SensorConfig,
                     cfg: LocalConfig) -> RobustFit:
    """The joint fit's diffuse-only model as a RobustFit without a lobe (what it keeps where no lobe is trusted)."""
    fx = _fixed_terms(obs, radiance, usable, sensor)
    kd0, chi2_0 = _diffuse_only(fx)
    n = len(kd0)
    return RobustFit(kd0, np.zeros_like(kd0), np.full(n, cfg.sigma_default), np.full(n, np.inf), np.full(n, np.inf),
                     usable.sum(axis=0), kd0, np.zeros(n), chi2_0, chi2_0, np.full(n, np.inf))


def partial_robust_fit(obs: Observations, radiance: np.ndarray, usable: np.ndarray, sensor: SensorConfig,
                       cfg: LocalConfig, lobe: np.ndarray) -> RobustFit:
    """robust_fit where lobe [N] is True, the diffuse-only model elsewhere (a lobe that cannot be measured)."""
    parts = []
    for idx, fit in ((np.nonzero(lobe)[0], robust_fit), (np.nonzero(~lobe)[0], diffuse_only_fit)):
        if len(idx):
            sub = select_points(obs, idx)
            parts.append((idx, fit(sub, radiance[:, idx], usable[:, idx], sensor, cfg)))
    if not parts:
        return diffuse_only_fit(obs, radiance, usable, sensor, cfg)
    n = radiance.shape[1]
    out = {}
    for f in fields(RobustFit):
        ref = np.asarray(getattr(parts[0][1], f.name))
        full = np.zeros((n, *ref.shape[1:]), ref.dtype)
        for idx, part in parts:
            full[idx] = getattr(part, f.name)
        out[f.name] = full
    return RobustFit(**out)


def robust_fit(
    obs: Observations, radiance: np.ndarray, usable: np.ndarray, sensor: SensorConfig, cfg: LocalConfig,
) -> RobustFit:
    """Weighted nonlinear least squares of eq. 1 on all usable observations of each point (variable projection)."""
    fx = _fixed_terms(obs, radiance, usable, sensor)
    a, w, cv = fx.a, fx.w, fx.cv
    th = obs.theta_r.astype(np.float64)
    n_pts = radiance.shape[1]

    def profile(sig: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return _profile(sig, fx, cfg.rho_s_max)

    grid = np.geomspace(cfg.sigma_min, cfg.sigma_max, cfg.sigma_grid)
    res = np.stack([profile(np.full(n_pts, s))[0] for s in grid])       # [G, N]
    k = np.argmin(res, axis=0)
    lo = np.log(grid[np.maximum(k - 1, 0)])
    hi = np.log(grid[np.minimum(k + 1, len(grid) - 1)])
    invphi = (math.sqrt(5) - 1) / 2
    c, d = hi - invphi * (hi - lo), lo + invphi * (hi - lo)
    fc, fd = profile(np.exp(c))[0], profile(np.exp(d))[0]
    for _ in range(cfg.refine_steps):                                     # golden section on log sigma
        left = fc < fd
        hi, lo = np.where(left, d, hi), np.where(left, lo, c)
        d_new, c_new = np.where(left, c, lo + invphi * (hi - lo)), np.where(left, hi - invphi * (hi - lo), d)
        f_new = profile(np.exp(np.where(left, c_new, d_new)))[0]
        fc, fd = np.where(left, f_new, fd), np.where(left, fc, f_new)
        c, d = c_new, d_new
    sigma = np.exp((lo + hi) / 2)
    final, x1, x2 = profile(sigma)
    better = final <= res[k, np.arange(n_pts)]
    sigma = np.where(better, sigma, grid[k])
    chi2_full, x1, x2 = profile(sigma)
    sd_sigma, sd_ks, sd_kd = _lobe_sd(sigma, x2, a, th, w, cv)
    kd0, chi2_0 = _diffuse_only(fx)           # the diffuse-only model, for the likelihood-ratio test of a lobe
    lobe_gain = chi2_0 - chi2_full
    return RobustFit(x1, x2, sigma, sd_sigma, sd_ks, usable.sum(axis=0), kd0, lobe_gain, chi2_full, chi2_0, sd_kd)


def _lobe_sd(sigma: np.ndarray, rho_s: np.ndarray, a: np.ndarray, th: np.ndarray, w: np.ndarray,
             cv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gauss-Newton sd of sigma, sum(rho_s) and sum(rho_d/pi) from the 3x3 Fisher matrix of (sum kd, sum ks, sigma)."""
    ks = rho_s.sum(axis=1)
    g = np.exp(-0.5 * (th / sigma[None]) ** 2) / cv[None]
    dsig = ks[None] * g * th**2 / sigma[None] ** 3
    cols = [a, g, dsig]
    fisher = np.empty((len(sigma), 3, 3))
    for i in range(3):
        for j in range(3):
            fisher[:, i, j] = np.sum(w / 3.0 * cols[i] * cols[j], axis=0)
    fisher += np.eye(3) * 1e-12 * np.trace(fisher, axis1=1, axis2=2)[:, None, None]
    try:
        cov = np.linalg.inv(fisher)
    except np.linalg.LinAlgError:
        cov = np.linalg.pinv(fisher)
    def sd(v: np.ndarray) -> np.ndarray:
        return np.where(np.isfinite(v) & (v >= 0), np.sqrt(np.abs(v)), np.inf)

    return sd(cov[:, 2, 2]), sd(cov[:, 1, 1]), sd(cov[:, 0, 0])


def diffuse_given_lobe(obs: Observations, images: np.ndarray, sensor: SensorConfig, cfg: LocalConfig,
                       rho_s: np.ndarray, sigma: np.ndarray, *, indirect: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """rho_d [N, 3] (>= 0) from each point's own usable observations with its lobe (rho_s [N, 3], sigma [N]) held
    fixed: eq. 1's weighted least squares in rho_d alone; also the reduced chi^2 [N] (inf without a degree of
    freedom) and the usable observations [N]. Where a point cannot measure its lobe, a lobe from elsewhere still
    lets its own observations give its albedo. indirect [P, N, 3]: diffusely interreflected irradiance at each
    observation (method II, eq. 8's H), lit by the same albedo: I = rho_d/pi (E cos theta_d + H) + specular."""
    radiance = to_radiance(images, sensor)
    usable = usable_observations(obs, images, sensor, cfg.cos_min)
    radiance = np.where(usable[..., None], radiance, 0.0)
    fx = _fixed_terms(obs, radiance, usable, sensor)
    g = np.exp(-0.5 * fx.th2 / np.maximum(sigma, 1e-12)[None] ** 2) / fx.cv[None]        # [P, N]
    y = np.where(usable[..., None], fx.wy / np.where(fx.w > 0, fx.w, 1.0)[..., None], 0.0)
    rest = y - g[..., None] * rho_s[None]                                                # [P, N, 3] per unit E
    basis = np.broadcast_to(fx.a[..., None], rest.shape)                                  # diffuse per unit E
    if indirect is not None:
        e = np.where(usable, obs.irradiance.astype(np.float64), 1.0)
        basis = basis + np.where(usable[..., None], np.asarray(indirect, np.float64) / e[..., None], 0.0)
    wb = fx.w[..., None] * basis
    a11 = np.sum(wb * basis, axis=0)
    kd = np.maximum(np.sum(wb * rest, axis=0), 0.0) / np.where(a11 > 0, a11, 1.0)
    chi2 = np.sum(fx.w[..., None] * (rest - basis * kd[None]) ** 2, axis=(0, 2))
    n_obs = usable.sum(axis=0)
    dof = 3 * n_obs - 3
    reduced = np.where(dof > 0, chi2 / np.maximum(dof, 1), np.inf)
    return np.pi * kd, reduced, n_obs


def estimate_local(
    obs: Observations, images: np.ndarray, sensor: SensorConfig, cfg: LocalConfig,
    fill_diffuse: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    specular: np.ndarray | None = None,
) -> LocalResult:
    """Method I on all surface points; images are the captured values [P, N, 3] in the order of obs.lamps.

    fill_diffuse(rho_d [N,3], state [N]) -> rho_d [N,3] supplies rho_d (3.2 fill) where no T_diff observation
    gave one, before the diffuse part is subtracted from the T_both observations (eq. 6); NaN where it has
    nothing to fill from (the paper variant then leaves the lobe there not estimable).
    specular [N] bool restricts the specular fit to the points where a lobe can be measured
    (estimation/planning/scene_analysis.py); elsewhere the result is what the full fit gives a point without a lobe.
    """
    radiance = to_radiance(images, sensor)
    usable = usable_observations(obs, images, sensor, cfg.cos_min)
    radiance = np.where(usable[..., None], radiance, 0.0)
    notes = np.where(clipped_observations(obs, images, sensor), NOTE_CLIPPED_EXCLUDED, 0).astype(np.uint32)
    n = radiance.shape[1]
    if cfg.variant == "paper":
        rho_d, has_d = diffuse_from_tdiff(obs, radiance, usable)
        d_state = np.where(has_d, ESTIMATED, NOT_ESTIMABLE).astype(np.uint32)
        rho_d_all = fill_diffuse(rho_d, d_state) if fill_diffuse is not None else rho_d
        # eq. 6 needs rho_d: where neither the point nor the fill gives one (NaN from the fill; without a fill,
        # any point not estimated) the lobe cannot be separated from the diffuse light and is not estimable
        known = np.isfinite(rho_d_all).all(axis=1) if fill_diffuse is not None else d_state == ESTIMATED
        points = known if specular is None else known & np.asarray(specular, bool)
        rho_s, sigma, s_state, s_notes = _two_point_at(obs, radiance, np.nan_to_num(rho_d_all), usable, sensor,
                                                       cfg, None if points.all() else points)
        # eq. 5 keeps its value (the paper's method), but an albedo above 1 is noted: light the model cannot explain
        over = (d_state == ESTIMATED) & (rho_d.max(axis=1) > 1.0 + RHO_D_SLACK)
        notes = notes | np.where(over, NOTE_MISFIT, 0).astype(np.uint32)
        return LocalResult(rho_d, rho_s, sigma, d_state, s_state, notes | s_notes, np.full(n, np.nan))
    if specular is None:
        fit = robust_fit(obs, radiance, usable, sensor, cfg)
    else:
        fit = partial_robust_fit(obs, radiance, usable, sensor, cfg, np.asarray(specular, bool))
    ks, sigma, n_obs = fit.ks, fit.sigma, fit.n_obs
    detected = (ks.sum(axis=1) > 0) & (fit.lobe_gain > cfg.lobe_chi2)
    trusted = (detected & (fit.sd_sigma < cfg.max_rel_sd_sigma * sigma)
               & (fit.sd_ks < cfg.max_rel_sd_sigma * ks.sum(axis=1)) & (n_obs >= 3) & (ks.max(axis=1) < cfg.rho_s_max)
               & (fit.sd_kd < cfg.max_rel_sd_rho_d * fit.kd.sum(axis=1)))
    # a lobe that is not detected, or whose (rho_s, sigma) the data do not pin down, is not kept: the point is
    # explained as diffuse (a wide, weak lobe could otherwise stand in for the albedo)
    rho_d = np.pi * np.where(trusted[:, None], fit.kd, fit.kd_diffuse)
    ks = np.where(trusted[:, None], ks, 0.0)
    # goodness of fit of the model kept: 3 channels per observation, 7 (lobe) or 3 (diffuse) parameters
    chi2 = np.where(trusted, fit.chi2, fit.chi2_diffuse)
    dof = 3 * n_obs - np.where(trusted, 7, 3)
    misfit = (dof > 0) & (chi2 > cfg.max_reduced_chi2 * np.maximum(dof, 1))
    # an albedo above 1 (RIG.md: rho_d in 0..1) from the diffuse-only model means light it cannot explain
    # (a lobe too broad to tell from the diffuse term, or interreflection): the model does not fit
    misfit |= ~trusted & (rho_d.max(axis=1) > 1.0 + RHO_D_SLACK)
    # rho_d is trusted only where the diffuse/specular split is settled: a lobe detected but not pinned down
    # leaves it open (a broad lobe can double the diffuse-only value), and so do fewer than 3 observations
    # (a lobe cannot be tested) unless every one is diffuse-only by eq. 3 (T_diff)
    testable = (n_obs >= 3) | ((usable & (obs.cls != T_DIFF)).sum(axis=0) == 0)
    d_state = np.where((n_obs >= 1) & ~misfit & ~(detected & ~trusted) & testable, ESTIMATED,
                       NOT_ESTIMABLE).astype(np.uint32)
    near_mirror = (np.where(usable, obs.theta_r, np.inf).min(axis=0) <= math.radians(cfg.detect_theta_deg))
    no_lobe = ~detected & (n_obs >= 2) & near_mirror
    s_state = np.where((trusted | no_lobe) & ~misfit, ESTIMATED, NOT_ESTIMABLE).astype(np.uint32)
    s_notes = (np.where(no_lobe, NOTE_SPECULAR_NOT_DETECTED, 0) | np.where(detected & ~trusted, NOTE_ILL_CONDITIONED, 0)
               | np.where(misfit, NOTE_MISFIT, 0))
    sigma = np.where(trusted, sigma, cfg.sigma_default)
    return LocalResult(rho_d, ks, sigma, d_state, s_state, notes | s_notes.astype(np.uint32), fit.sd_sigma)
