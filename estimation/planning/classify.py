"""Model-based pixel classes: diffuse-only where eq. 1's specular term is below the sensor noise.

An alternative to the paper's angle test of eq. 3 (theta_r > theta_th1), which with this rig's lamps close to
the camera leaves many points facing the camera without any diffuse-only observation (RIG.md). Here an
observation counts as diffuse-only (T_DIFF) where the largest specular term the object can have, given upper
bounds on rho_s and sigma, is below noise_k times the noise standard deviation of the diffuse signal at an
assumed albedo. T_BOTH stays the paper's eq. 4 (theta_r <= theta_th2) where the observation is not
diffuse-only, and the rest of the visible observations are T_NONE.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimation.core.noise import noise_sd
from estimation.core.observe import NOT_VISIBLE, T_BOTH, T_DIFF, T_NONE, Observations
from estimation.core.rig import RigConfig, SensorConfig


@dataclass(frozen=True)
class ModelClassConfig:
    """Bounds of the model-based classification ([planner.model] of configs/estimation.toml)."""

    sigma_max: float = 0.15   # radians: no surface is rougher than this
    rho_s_max: float = 0.6    # no surface has a larger specular coefficient
    rho_d: float = 0.5        # albedo at which the diffuse signal (and so its noise) is evaluated
    noise_k: float = 1.0      # the specular bound must be below noise_k noise standard deviations


def specular_bound(
    irradiance: np.ndarray, theta_r: np.ndarray, cos_v: np.ndarray, rho_s_max: float, sigma_max: float,
) -> np.ndarray:
    """Largest specular radiance of eq. 1, (Y/D^2) rho_s exp(-theta_r^2/2sigma^2)/cos(theta_v), over the bounds."""
    cv = np.maximum(cos_v, 1e-6)
    return irradiance * rho_s_max * np.exp(-0.5 * (theta_r / sigma_max) ** 2) / cv


def diffuse_radiance(irradiance: np.ndarray, cos_d: np.ndarray, rho_d: float) -> np.ndarray:
    """Diffuse radiance of eq. 1, (Y/D^2) (rho_d/pi) cos(theta_d)."""
    return irradiance * (rho_d / np.pi) * np.maximum(cos_d, 0.0)


def negligible_specular(obs: Observations, sensor: SensorConfig, cfg: ModelClassConfig) -> np.ndarray:
    """[P, N] bool: the bounded specular term is below noise_k x the noise sd of the diffuse signal."""
    spec = sensor.gain * specular_bound(obs.irradiance, obs.theta_r, obs.cos_v[None], cfg.rho_s_max, cfg.sigma_max)
    diff = sensor.gain * diffuse_radiance(obs.irradiance, obs.cos_d, cfg.rho_d)
    return spec < cfg.noise_k * noise_sd(diff, sensor)


def model_classes(obs: Observations, rig: RigConfig, cfg: ModelClassConfig) -> np.ndarray:
    """[P, N] int8 classes: T_DIFF where the specular term is negligible, else eq. 4's T_BOTH, else T_NONE."""
    visible = obs.visible
    diffuse_only = visible & negligible_specular(obs, rig.sensor, cfg)
    cls = np.where(visible, T_NONE, NOT_VISIBLE).astype(np.int8)
    cls[visible & (obs.theta_r <= rig.theta_th2)] = T_BOTH
    cls[diffuse_only] = T_DIFF
    return cls
