"""Lamp planning by predicted parameter uncertainty (after Lensch et al. 2003, "Planned sampling of BRDFs").

For every surface point and candidate lamp, the Jacobian of eq. 1 with respect to (rho_d, rho_s, sigma) at a
prior guess, divided by the sensor noise at the predicted value, gives that observation's Fisher information
J J^T / var. Parameters are measured in units of their prior standard deviation, so the prior adds the identity
(the regularisation) and a point's predicted standard deviations are sqrt(diag((I + sum_p J_p J_p^T/var_p)^-1)),
each at most 1. The greedy planner adds the lamp that most lowers the sum of these normalised standard
deviations over all points and stops when the best lamp lowers it by less than stop_fraction x its value with
no lamp (3 per point), or at max_lamps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimation.core.brdf import COS_EPS, specular_lobe
from estimation.core.noise import noise_sd
from estimation.core.observe import Observations
from estimation.core.rig import SensorConfig

PARAMS = ("rho_d", "rho_s", "sigma")
# Upper triangle of a symmetric 3x3 matrix as 6 values: (0,0) (0,1) (0,2) (1,1) (1,2) (2,2).
TRI = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
# Candidate lamps evaluated at once in the greedy loop (bounds the [block, N] float32 temporaries).
LAMP_BLOCK = 8


@dataclass(frozen=True)
class UncertaintyConfig:
    """Prior guess, prior spread and stopping rule ([planner.uncertainty] of configs/estimation.toml)."""

    rho_d: float = 0.5
    rho_s: float = 0.25
    sigma: float = 0.12
    sd_rho_d: float = 0.5
    sd_rho_s: float = 0.5
    sd_sigma: float = 0.1
    stop_fraction: float = 0.002
    max_lamps: int = 20

    @property
    def prior(self) -> np.ndarray:
        """The prior guess (rho_d, rho_s, sigma)."""
        return np.array([self.rho_d, self.rho_s, self.sigma])

    @property
    def prior_sd(self) -> np.ndarray:
        """The prior standard deviations, the units the parameters are measured in."""
        return np.array([self.sd_rho_d, self.sd_rho_s, self.sd_sigma])


@dataclass(frozen=True)
class UncertaintySelection:
    """Lamps chosen by the uncertainty planner and the predicted standard deviations they reach."""

    rows: np.ndarray    # [m] rows of the chosen lamps in the [P, N] observation arrays, in pick order
    lamps: np.ndarray   # [m] lamp indices in pick order
    scores: np.ndarray  # [m + 1] sum of normalised predicted sds after 0..m picks
    sd: np.ndarray      # [N, 3] predicted standard deviation of (rho_d, rho_s, sigma) with the chosen lamps


def model_value_and_jacobian(
    irradiance: np.ndarray, cos_d: np.ndarray, cos_v: np.ndarray, theta_r: np.ndarray,
    rho_d: float, rho_s: float, sigma: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 1's radiance and its derivatives d/d(rho_d, rho_s, sigma) [..., 3], per lamp observation."""
    cv = np.maximum(cos_v, COS_EPS)
    cd = np.maximum(cos_d, 0.0)
    lobe = specular_lobe(theta_r, sigma)
    d_rho_d = irradiance * cd / np.pi
    d_rho_s = irradiance * lobe / cv
    d_sigma = rho_s * d_rho_s * theta_r**2 / sigma**3
    value = rho_d * d_rho_d + rho_s * d_rho_s
    return value, np.stack([d_rho_d, d_rho_s, d_sigma], axis=-1)


def observation_factors(obs: Observations, sensor: SensorConfig, cfg: UncertaintyConfig) -> np.ndarray:
    """[P, N, 3] float32 w = J / noise sd per observation, parameters in prior-sd units (information w w^T).

    Zero where the lamp does not light the point (eq. 2 or shadow) or the predicted value clips.
    """
    value, jac = model_value_and_jacobian(obs.irradiance, obs.cos_d, obs.cos_v[None].astype(np.float32),
                                          obs.theta_r, cfg.rho_d, cfg.rho_s, cfg.sigma)
    value = sensor.gain * value
    usable = obs.visible & (value < sensor.saturation)
    scale = np.where(usable, sensor.gain / noise_sd(value, sensor), 0.0).astype(np.float32)
    return jac * scale[..., None] * cfg.prior_sd.astype(np.float32)


def covariance_after(factors: np.ndarray) -> np.ndarray:
    """[N, 6] covariance (prior-sd units, upper triangle) with the prior and the observations factors [k, N, 3]."""
    info = np.zeros((factors.shape[1], 6))
    info[:, [0, 3, 5]] = 1.0
    for t, (i, j) in enumerate(TRI):
        info[:, t] += np.einsum("kn,kn->n", factors[..., i].astype(np.float64), factors[..., j].astype(np.float64))
    return symmetric_inverse(info)


def symmetric_inverse(f: np.ndarray) -> np.ndarray:
    """Inverse of symmetric 3x3 matrices given as upper triangles [..., 6], same layout."""
    a, b, c, d, e, g = (f[..., k] for k in range(6))
    co = np.stack([d * g - e * e, c * e - b * g, b * e - c * d, a * g - c * c, b * c - a * e, a * d - b * b], -1)
    det = a * co[..., 0] + b * co[..., 1] + c * co[..., 2]
    return co / det[..., None]


def rank_one_diagonal(cov: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Diagonal [..., 3] of (C^-1 + w w^T)^-1 = C - (C w)(C w)^T / (1 + w^T C w) (Sherman-Morrison)."""
    c00, c01, c02, c11, c12, c22 = (cov[..., k] for k in range(6))
    w0, w1, w2 = w[..., 0], w[..., 1], w[..., 2]
    u0 = c00 * w0 + c01 * w1 + c02 * w2
    u1 = c01 * w0 + c11 * w1 + c12 * w2
    u2 = c02 * w0 + c12 * w1 + c22 * w2
    inv = 1.0 / (1.0 + u0 * w0 + u1 * w1 + u2 * w2)
    return np.stack([c00 - u0 * u0 * inv, c11 - u1 * u1 * inv, c22 - u2 * u2 * inv], axis=-1)


def rank_one_update(cov: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Full covariance [N, 6] after adding one observation's information w w^T (Sherman-Morrison)."""
    full = np.stack([cov[:, [0, 1, 2]], cov[:, [1, 3, 4]], cov[:, [2, 4, 5]]], axis=1)   # [N, 3, 3]
    u = np.einsum("nkl,nl->nk", full, w.astype(np.float64))
    inv = 1.0 / (1.0 + np.einsum("nk,nk->n", u, w))
    return cov - np.stack([u[:, i] * u[:, j] for i, j in TRI], axis=-1) * inv[:, None]


def sd_of(cov: np.ndarray) -> np.ndarray:
    """Standard deviations [..., 3] (prior-sd units, at most 1) from covariances [..., 6]."""
    return np.sqrt(np.clip(cov[..., [0, 3, 5]], 0.0, 1.0))


def predicted_sd(factors: np.ndarray, rows: np.ndarray, cfg: UncertaintyConfig) -> np.ndarray:
    """[N, 3] predicted standard deviation of (rho_d, rho_s, sigma) with the lamps at `rows` of factors [P, N, 3]."""
    return sd_of(covariance_after(factors[np.asarray(rows, np.int64)])) * cfg.prior_sd


def candidate_scores(factors: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """[P] sum over points of normalised predicted sds if each lamp were added to the current covariance [N, 6]."""
    out = np.empty(len(factors))
    c32 = cov.astype(np.float32)
    for s in range(0, len(factors), LAMP_BLOCK):
        blk = slice(s, min(s + LAMP_BLOCK, len(factors)))
        diag = rank_one_diagonal(c32[None], factors[blk])
        out[blk] = np.sqrt(np.clip(diag, 0.0, 1.0)).sum(axis=(1, 2), dtype=np.float64)
    return out


def greedy_uncertainty(factors: np.ndarray, lamps: np.ndarray, cfg: UncertaintyConfig) -> UncertaintySelection:
    """Pick lamps one by one, each the one that most lowers the sum of normalised predicted sds."""
    n_p, n = factors.shape[:2]
    cov = covariance_after(factors[:0])
    scores = [3.0 * n]
    chosen: list[int] = []
    limit = n_p if cfg.max_lamps <= 0 else min(n_p, cfg.max_lamps)
    while len(chosen) < limit:
        cand = candidate_scores(factors, cov)
        cand[chosen] = np.inf
        best = int(np.argmin(cand))
        cov_new = rank_one_update(cov, factors[best])
        score = float(sd_of(cov_new).sum())
        if scores[-1] - score < cfg.stop_fraction * scores[0]:
            break
        chosen.append(best)
        cov = cov_new
        scores.append(score)
    rows = np.asarray(chosen, np.int64)
    return UncertaintySelection(rows=rows, lamps=np.asarray(lamps, np.int64)[rows], scores=np.asarray(scores),
                                sd=sd_of(cov) * cfg.prior_sd)


def sd_image(pixels: np.ndarray, sd: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Lay per-point sds [N, 3] out on the image grid [n_rows, n_cols, 3], NaN where there is no point."""
    out = np.full((shape[0] * shape[1], sd.shape[-1]), np.nan)
    out[pixels] = sd
    return out.reshape(*shape, sd.shape[-1])
