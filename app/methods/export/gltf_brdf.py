"""RIG.md's eq. 1 in glTF 2.0's metallic-roughness model (+ KHR_materials_specular): the mapping and its error.

glTF's dielectric BRDF (glTF 2.0 Appendix B, KHR_materials_specular "Implementation") with metallic = 0 is
    f = F * D * Vis + (1 - max_rgb(F)) * baseColor / pi,
    F = f0 + (w - f0) * (1 - |V.H|)^5,  f0 = min(0.04 * specularColor, 1) * w,
    D = a^2 / (pi ((N.H)^2 (a^2 - 1) + 1)^2),  a = roughness^2,
    Vis = 1 / (2 (|N.V| sqrt(a^2 + (1 - a^2)(N.L)^2) + |N.L| sqrt(a^2 + (1 - a^2)(N.V)^2))).
At N.L = N.V = N.H = 1, D * Vis = 1 / (4 pi a^2) and eq. 1's lobe is rho_s; the mapping matches that peak:
    a = ALPHA_PER_SIGMA * sigma,  F0 = 4 pi a^2 rho_s (RGB),  w = max_rgb(F0) (clipped to 1),
    specularColor = F0 / (0.04 w) (so f0 = F0 and the largest channel has no Fresnel rise),
    baseColor = rho_d / (1 - w) (so the diffuse part is rho_d / pi).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimation.core.brdf import brdf as eq1_brdf
from estimation.core.brdf import dot, normalize

# GGX's a per eq. 1 sigma: chosen by measurement (docs/export.md). Of a = 1.0, 1.1, 1.2, 1.3, sqrt(2) (the
# Beckmann-equivalent slope) and 2 (equal curvature at the peak) times sigma, 1.2 gave the smallest or nearly the
# smallest radiance-weighted difference at the rig's directions and over the hemisphere on simulated duck and vase
# sessions estimated with method I (GGX's long tail makes a narrower a fit the Gaussian lobe's body better).
ALPHA_PER_SIGMA = 1.2
# glTF's dielectric f0 for its default index of refraction 1.5: ((1.5 - 1) / (1.5 + 1))^2.
DIELECTRIC_F0 = 0.04
# specularColorFactor written to the file: the specular colour texture holds F0 / w in [0, 1] and this factor
# scales it to F0 / (0.04 w), which KHR_materials_specular allows above 1 (the product is clipped to 1).
SPECULAR_COLOR_FACTOR = 1.0 / DIELECTRIC_F0
# The smallest roughness^2 written: glTF's D is singular at a = 0 (Appendix B, note on zero roughness).
MIN_ALPHA = 1e-3
# The largest specular strength w that baseColor = rho_d / (1 - w) divides by (w = 1 leaves no diffuse part).
MAX_DIVIDED_SPECULAR = 1.0 - 1e-6


@dataclass(frozen=True)
class GltfMaterial:
    """Per-point glTF parameters (linear values, before any 8-bit encoding)."""

    base_color: np.ndarray      # [..., 3] in [0, 1]
    roughness: np.ndarray       # [...] in [0, 1]
    specular_color: np.ndarray  # [..., 3] F0 / w in [0, 1] (the texture; times SPECULAR_COLOR_FACTOR in the file)
    specular: np.ndarray        # [...] w in [0, 1], the KHR_materials_specular strength


def gltf_material(rho_d: np.ndarray, rho_s: np.ndarray, sigma: np.ndarray) -> GltfMaterial:
    """Eq. 1's parameters -> glTF metallic-roughness + KHR_materials_specular (module docstring); NaN as 0."""
    rho_d, rho_s = (np.nan_to_num(np.asarray(a, np.float64)) for a in (rho_d, rho_s))
    sigma = np.nan_to_num(np.asarray(sigma, np.float64))
    alpha = np.clip(ALPHA_PER_SIGMA * sigma, MIN_ALPHA, 1.0)
    f0 = np.clip(4 * np.pi * alpha[..., None] ** 2 * np.maximum(rho_s, 0.0), 0.0, 1.0)
    w = f0.max(axis=-1)
    colour = np.where(w[..., None] > 0, f0 / np.where(w > 0, w, 1.0)[..., None], 0.0)
    base = np.clip(np.maximum(rho_d, 0.0) / (1.0 - np.minimum(w, MAX_DIVIDED_SPECULAR))[..., None], 0.0, 1.0)
    return GltfMaterial(base_color=base, roughness=np.sqrt(alpha), specular_color=colour, specular=w)


def gltf_brdf(normals: np.ndarray, l_dir: np.ndarray, v_dir: np.ndarray, m: GltfMaterial) -> np.ndarray:
    """glTF's dielectric BRDF with KHR_materials_specular (module docstring), [..., 3]; 0 below the horizon."""
    nl, nv = dot(normals, l_dir), dot(normals, v_dir)
    h = normalize(l_dir + v_dir)
    nh, vh = dot(normals, h), np.abs(dot(v_dir, h))
    a2 = np.maximum(m.roughness, np.sqrt(MIN_ALPHA)) ** 4
    lit = (nl > 0) & (nv > 0)
    nl_, nv_ = np.where(lit, nl, 1.0), np.where(lit, nv, 1.0)
    d = a2 / (np.pi * ((nh ** 2) * (a2 - 1) + 1) ** 2)
    vis = 1.0 / (2 * (nv_ * np.sqrt(a2 + (1 - a2) * nl_ ** 2) + nl_ * np.sqrt(a2 + (1 - a2) * nv_ ** 2)))
    w = m.specular[..., None]
    f0 = np.minimum(DIELECTRIC_F0 * SPECULAR_COLOR_FACTOR * m.specular_color, 1.0) * w
    fresnel = f0 + (w - f0) * ((1 - vh) ** 5)[..., None]
    f = fresnel * (d * vis)[..., None] + (1 - fresnel.max(axis=-1, keepdims=True)) * m.base_color / np.pi
    return np.where(lit[..., None], f, 0.0)


def radiance_difference(normals: np.ndarray, l_dir: np.ndarray, v_dir: np.ndarray, rho_d: np.ndarray,
                        rho_s: np.ndarray, sigma: np.ndarray, m: GltfMaterial) -> tuple[np.ndarray, np.ndarray]:
    """Per point, summed over its direction pairs (axis 0) and RGB: |L_glTF - L_eq1| and |L_eq1|, with
    L = f cos(theta_d) the radiance reflected per unit irradiance."""
    cos_d = np.clip(dot(normals, l_dir), 0.0, None)[..., None]
    f1 = eq1_brdf(normals, l_dir, v_dir, rho_d, rho_s, sigma) * cos_d
    fg = gltf_brdf(normals, l_dir, v_dir, m) * cos_d
    return np.abs(fg - f1).sum(axis=(0, -1)), np.abs(f1).sum(axis=(0, -1))
