"""The RIG.md reflectance model."""

import numpy as np

from estimation.core.brdf import brdf, direct_radiance, half_angle, normalize, reflected_radiance


def test_direct_radiance_matches_eq1_by_hand():
    n = np.array([[0.0, 0.0, 1.0]])
    p = np.zeros((1, 3))
    v = normalize(np.array([[0.3, 0.0, 1.0]]))
    lamp = np.array([[-0.1, 0.05, 0.4]])
    rho_d, rho_s, sigma = np.array([[0.5, 0.4, 0.3]]), np.array([[0.2, 0.2, 0.2]]), np.array([0.15])
    d = np.linalg.norm(lamp[0])
    ldir = lamp[0] / d
    h = (ldir + v[0]) / np.linalg.norm(ldir + v[0])
    tr = np.arccos(h[2])
    want = (1 / d**2) * (rho_d[0] / np.pi * ldir[2] + rho_s[0] * np.exp(-tr**2 / (2 * 0.15**2)) / v[0, 2])
    np.testing.assert_allclose(direct_radiance(p, n, v, lamp, 1.0, rho_d, rho_s, sigma)[0], want, rtol=1e-12)


def test_brdf_is_symmetric_and_consistent_with_eq1():
    rng = np.random.default_rng(1)
    n = np.tile([0.0, 0.0, 1.0], (100, 1))
    a = normalize(rng.normal(size=(100, 3)) + [0, 0, 1.5])
    b = normalize(rng.normal(size=(100, 3)) + [0, 0, 1.5])
    rd, rs, sg = rng.random((100, 3)), rng.random((100, 3)), 0.05 + rng.random(100)
    np.testing.assert_allclose(brdf(n, a, b, rd, rs, sg), brdf(n, b, a, rd, rs, sg), rtol=1e-12)
    lit = (a[:, 2] > 0) & (b[:, 2] > 0)
    radiance = reflected_radiance(a[:, 2], b[:, 2], half_angle(n, a, b), rd, rs, sg)
    np.testing.assert_allclose((brdf(n, a, b, rd, rs, sg) * a[:, 2:3])[lit], radiance[lit], rtol=1e-12)


def test_nothing_reflected_below_the_horizon():
    n = np.array([[0.0, 0.0, 1.0]])
    below = np.array([[0.0, 0.6, -0.8]])
    up = np.array([[0.0, 0.0, 1.0]])
    one = np.ones((1, 3))
    assert np.all(brdf(n, below, up, one, one, np.array([0.1])) == 0)
    assert np.all(reflected_radiance(np.array([-0.8]), np.array([1.0]), np.array([0.3]), one, one,
                                     np.array([0.1])) == 0)
