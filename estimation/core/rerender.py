"""Forward re-rendering of the captured views from estimated parameters (direct light, eq. 1)."""

from __future__ import annotations

import numpy as np

from estimation.core.brdf import reflected_radiance
from estimation.core.observe import Observations


def render_direct(obs: Observations, rho_d: np.ndarray, rho_s: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Radiance of every surface point under every observed lamp [P, N, 3]; zero where shadowed or unlit."""
    cos_v = np.broadcast_to(obs.cos_v[None], obs.cos_d.shape)
    rad = reflected_radiance(obs.cos_d.astype(np.float64), cos_v, obs.theta_r.astype(np.float64),
                             rho_d[None], rho_s[None], sigma[None])
    return np.where(obs.visible[..., None], obs.irradiance[..., None] * rad, 0.0)
