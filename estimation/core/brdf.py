"""The reflectance model of RIG.md (seed paper eq. 1): simplified Torrance-Sparrow, vectorised."""

from __future__ import annotations

import numpy as np

# Cosines below this count as zero: the specular term's 1/cos(theta_v) and the BRDF's 1/cos(theta_d)
# are evaluated only where the geometry is actually lit and seen.
COS_EPS = 1e-6


def normalize(v: np.ndarray) -> np.ndarray:
    """Unit vectors along the last axis (zero vectors stay zero)."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product along the last axis."""
    return np.einsum("...k,...k->...", a, b)


def tangent_frame(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents completing unit normals n [M, 3] to an orthonormal frame (Duff et al. 2017)."""
    s = np.where(n[:, 2] >= 0, 1.0, -1.0)
    a = -1.0 / (s + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t1 = np.stack([1 + s * n[:, 0] ** 2 * a, s * b, -s * n[:, 0]], axis=1)
    t2 = np.stack([b, s + n[:, 1] ** 2 * a, -n[:, 1]], axis=1)
    return t1, t2


def half_angle(n: np.ndarray, l_dir: np.ndarray, v_dir: np.ndarray) -> np.ndarray:
    """theta_r = angle(N, H), H the bisector of unit L and V."""
    h = normalize(l_dir + v_dir)
    return np.arccos(np.clip(dot(n, h), -1.0, 1.0))


def specular_lobe(theta_r: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """exp(-theta_r^2 / (2 sigma^2)), the Gaussian facet distribution of eq. 1."""
    return np.exp(-0.5 * (theta_r / sigma) ** 2)


def reflected_radiance(
    cos_d: np.ndarray, cos_v: np.ndarray, theta_r: np.ndarray,
    rho_d: np.ndarray, rho_s: np.ndarray, sigma: np.ndarray,
) -> np.ndarray:
    """(rho_d/pi) cos(theta_d) + rho_s exp(-theta_r^2/2sigma^2)/cos(theta_v): eq. 1 per unit irradiance scale.

    Radiance reflected towards V per unit Y/D^2; zero where cos_d or cos_v <= 0. rho_* may carry a trailing
    RGB axis, the geometry arrays broadcast against it with [..., None].
    """
    lit = (cos_d > COS_EPS) & (cos_v > COS_EPS)
    cd = np.where(lit, cos_d, 0.0)[..., None]
    cv = np.where(lit, cos_v, 1.0)[..., None]
    lobe = np.where(lit, specular_lobe(theta_r, sigma), 0.0)[..., None]
    return rho_d / np.pi * cd + rho_s * lobe / cv


def direct_radiance(
    points: np.ndarray, normals: np.ndarray, v_dir: np.ndarray, lamp_pos: np.ndarray, intensity: np.ndarray,
    rho_d: np.ndarray, rho_s: np.ndarray, sigma: np.ndarray,
) -> np.ndarray:
    """Eq. 1: radiance towards V from one point lamp of intensity Y at lamp_pos (no shadow test), [..., 3]."""
    to_lamp = lamp_pos - points
    d2 = dot(to_lamp, to_lamp)
    l_dir = to_lamp / np.sqrt(d2)[..., None]
    cos_d = dot(normals, l_dir)
    cos_v = dot(normals, v_dir)
    theta_r = half_angle(normals, l_dir, v_dir)
    scale = np.asarray(intensity) / d2
    return scale[..., None] * reflected_radiance(cos_d, cos_v, theta_r, rho_d, rho_s, sigma)


def brdf(
    normals: np.ndarray, l_dir: np.ndarray, v_dir: np.ndarray,
    rho_d: np.ndarray, rho_s: np.ndarray, sigma: np.ndarray,
) -> np.ndarray:
    """f = rho_d/pi + rho_s exp(-theta_r^2/2sigma^2)/(cos theta_d cos theta_v), [..., 3]; 0 below the horizon.

    Symmetric in L and V, the same f at every bounce (RIG.md).
    """
    cos_d = dot(normals, l_dir)
    cos_v = dot(normals, v_dir)
    theta_r = half_angle(normals, l_dir, v_dir)
    lit = (cos_d > COS_EPS) & (cos_v > COS_EPS)
    denom = np.where(lit, cos_d * cos_v, 1.0)[..., None]
    lobe = np.where(lit, specular_lobe(theta_r, sigma), 0.0)[..., None]
    return np.where(lit[..., None], rho_d / np.pi + rho_s * lobe / denom, 0.0)
