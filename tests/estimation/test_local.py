"""Method I on synthetic observations: accuracy and the numerically stiff cases of issue 4."""

import math

import numpy as np
import pytest

from estimation.core.observe import NOT_VISIBLE, T_BOTH, T_DIFF, T_NONE, Observations
from estimation.core.rig import SensorConfig
from estimation.core.states import ESTIMATED, NOT_ESTIMABLE, NOTE_CLIPPED_EXCLUDED, NOTE_ILL_CONDITIONED
from estimation.local import LocalConfig, estimate_local

SENSOR = SensorConfig()
QUIET = SensorConfig(read_noise=1e-6, full_well=1e12, bits=0)


def make_obs(cos_d, theta_r, cos_v, irradiance=10.0, visible=None):
    """Observations of N points under P lamps with the given [P, N] geometry (classes from paper thresholds)."""
    cos_d = np.asarray(cos_d, np.float64)
    theta_r = np.asarray(theta_r, np.float64)
    p, n = cos_d.shape
    vis = np.ones((p, n), bool) if visible is None else np.asarray(visible)
    vis = vis & (cos_d > 0) & (np.asarray(cos_v)[None] > 0)
    cls = np.where(vis, T_NONE, NOT_VISIBLE).astype(np.int8)
    cls[vis & (theta_r > math.radians(60))] = T_DIFF
    cls[vis & (theta_r <= math.radians(20))] = T_BOTH
    return Observations(
        pixels=np.arange(n), points=np.zeros((n, 3)), normals=np.tile([1.0, 0, 0], (n, 1)),
        view=np.tile([1.0, 0, 0], (n, 1)), cos_v=np.asarray(cos_v, np.float64), lamps=np.arange(p),
        irradiance=np.full((p, n), irradiance, np.float32), cos_d=cos_d.astype(np.float32),
        theta_r=theta_r.astype(np.float32), shadowed=np.zeros((p, n), bool), cls=cls,
        interior=np.ones(n, bool), shadow_rays=0, shadows_skipped=True)


def render(obs, rho_d, rho_s, sigma, sensor, seed=0, noise=True):
    """Eq. 1 for synthetic observations, exposed by the sensor model."""
    e = obs.irradiance.astype(np.float64)[..., None]
    lobe = np.exp(-obs.theta_r.astype(np.float64) ** 2 / (2 * sigma[None] ** 2))[..., None]
    rad = e * (rho_d[None] / np.pi * obs.cos_d[..., None] + rho_s[None] * lobe / obs.cos_v[None, :, None])
    rad = np.where(obs.visible[..., None], rad, 0.0)
    if not noise:
        return rad
    from sim.sensor import expose
    return expose(rad, sensor, np.random.default_rng(seed)).astype(np.float64)


def geometry(n=400, p=12, seed=1, theta_max_deg=70.0):
    """Random plausible observation geometry: theta_r spread from the mirror direction to T_diff."""
    rng = np.random.default_rng(seed)
    theta_r = np.radians(rng.uniform(0, theta_max_deg, (p, n)))
    theta_r[0] = np.radians(rng.uniform(0, 4, n))      # one observation near the mirror direction
    theta_r[1] = np.radians(rng.uniform(8, 16, n))     # a second T_both well apart
    theta_r[2] = np.radians(rng.uniform(62, 75, n))    # a T_diff
    cos_d = rng.uniform(0.4, 1.0, (p, n))
    cos_v = rng.uniform(0.5, 1.0, n)
    return make_obs(cos_d, theta_r, cos_v)


def truth(n, rho_s=0.3, sigma=0.15, rho_d=(0.6, 0.4, 0.2)):
    return np.tile(rho_d, (n, 1)), np.full((n, 3), rho_s), np.full(n, sigma)


@pytest.mark.parametrize("variant", ["paper", "robust"])
def test_noise_free_recovers_parameters(variant):
    obs = geometry()
    rd, rs, sg = truth(obs.cos_v.size)
    res = estimate_local(obs, render(obs, rd, rs, sg, QUIET, noise=False), QUIET, LocalConfig(variant=variant))
    ok = (res.diffuse_state == ESTIMATED) & (res.specular_state == ESTIMATED)
    assert ok.mean() > 0.95
    np.testing.assert_allclose(res.rho_d[ok], rd[ok], rtol=1e-3)
    np.testing.assert_allclose(res.rho_s[ok], rs[ok], rtol=2e-3)
    np.testing.assert_allclose(res.sigma[ok], sg[ok], rtol=2e-3)


def test_nearly_equal_theta_r_is_detected_never_inf_nan_or_negative():
    n = 200
    theta1 = np.radians(np.full(n, 5.0))
    theta_r = np.stack([theta1, theta1 + np.radians(0.05), np.radians(np.full(n, 70.0))])
    obs = make_obs(np.full((3, n), 0.8), theta_r, np.full(n, 0.9))
    rd, rs, sg = truth(n)
    img = render(obs, rd, rs, sg, SENSOR)
    res = estimate_local(obs, img, SENSOR, LocalConfig(variant="paper"))
    assert np.isfinite(res.sigma).all() and (res.sigma > 0).all() and np.isfinite(res.rho_s).all()
    assert (res.specular_state == NOT_ESTIMABLE).all()
    assert np.all(res.notes & NOTE_ILL_CONDITIONED)


def test_negative_specular_residual_is_not_turned_into_a_lobe():
    n = 300
    obs = geometry(n)
    rd, rs, sg = truth(n, rho_s=0.0)
    img = render(obs, rd, rs, sg, SENSOR, seed=4)
    for variant in ("paper", "robust"):
        res = estimate_local(obs, img, SENSOR, LocalConfig(variant=variant))
        assert np.isfinite(res.rho_s).all() and (res.rho_s >= 0).all()
        est = res.specular_state == ESTIMATED
        assert est.mean() > 0.9
        assert np.abs(res.rho_s[est]).max() < 0.02  # a diffuse surface: rho_s ~ 0, not amplified noise


@pytest.mark.parametrize("which", ["theta_v", "theta_d"])
def test_grazing_observations_stay_finite_and_are_excluded(which):
    n = 100
    obs0 = geometry(n)
    cos_d, cos_v = obs0.cos_d.astype(np.float64).copy(), obs0.cos_v.copy()
    if which == "theta_v":
        cos_v[:50] = 1e-4
    else:
        cos_d[:, :50] = 1e-5
    obs = make_obs(cos_d, obs0.theta_r, cos_v)
    rd, rs, sg = truth(n)
    for variant in ("paper", "robust"):
        res = estimate_local(obs, render(obs, rd, rs, sg, SENSOR), SENSOR, LocalConfig(variant=variant))
        for a in (res.rho_d, res.rho_s, res.sigma):
            assert np.isfinite(a).all()
        assert (res.diffuse_state[:50] == NOT_ESTIMABLE).all() or (res.specular_state[:50] == NOT_ESTIMABLE).all()


@pytest.mark.parametrize("sigma,rtol", [(0.01, 0.10), (0.5, 0.10)])
def test_extreme_roughness_is_recovered_by_the_robust_fit(sigma, rtol):
    n = 300
    rng = np.random.default_rng(3)
    p = 20
    theta_r = np.radians(rng.uniform(0, 70, (p, n)))
    theta_r[0] = np.radians(rng.uniform(0.0, 0.3, n)) if sigma < 0.05 else theta_r[0]
    theta_r[1] = np.radians(rng.uniform(0.5, 1.0, n)) if sigma < 0.05 else theta_r[1]
    obs = make_obs(rng.uniform(0.4, 1, (p, n)), theta_r, rng.uniform(0.5, 1, n))
    rd, rs, sg = truth(n, sigma=sigma)
    res = estimate_local(obs, render(obs, rd, rs, sg, SENSOR), SENSOR, LocalConfig(variant="robust"))
    est = res.specular_state == ESTIMATED
    assert est.mean() > 0.8
    assert np.median(np.abs(res.sigma[est] - sigma) / sigma) < rtol
    assert (res.sigma > 0).all() and np.isfinite(res.rho_s).all()


def test_clipped_observations_are_excluded_and_noted():
    n = 100
    obs = geometry(n)
    rd, rs, sg = truth(n)
    img = render(obs, rd, rs, sg, QUIET, noise=False)
    img[0, :50] = QUIET.saturation  # the near-mirror observation saturated on half the points
    res = estimate_local(obs, img, QUIET, LocalConfig(variant="robust"))
    assert np.all(res.notes[:50] & NOTE_CLIPPED_EXCLUDED) and not np.any(res.notes[50:] & NOTE_CLIPPED_EXCLUDED)
    est = res.specular_state[:50] == ESTIMATED
    np.testing.assert_allclose(res.sigma[:50][est], 0.15, rtol=1e-2)


def test_nan_pixels_are_ignored():
    n = 100
    obs = geometry(n)
    rd, rs, sg = truth(n)
    img = render(obs, rd, rs, sg, SENSOR)
    img[:, :10] = np.nan
    img[3, 10:20] = np.inf
    for variant in ("paper", "robust"):
        res = estimate_local(obs, img, SENSOR, LocalConfig(variant=variant))
        assert np.isfinite(res.rho_d).all() and np.isfinite(res.sigma).all()
        assert (res.diffuse_state[:10] == NOT_ESTIMABLE).all()


def test_black_surface_gives_small_non_negative_albedo():
    n = 200
    obs = geometry(n)
    rd, rs, sg = truth(n, rho_d=(0.002, 0.002, 0.002), rho_s=0.0)
    for variant in ("paper", "robust"):
        res = estimate_local(obs, render(obs, rd, rs, sg, SENSOR), SENSOR, LocalConfig(variant=variant))
        assert (res.rho_d >= 0).all() and np.isfinite(res.rho_d).all()
        est = res.diffuse_state == ESTIMATED
        assert np.abs(res.rho_d[est] - 0.002).mean() < 0.01


def test_diffuse_given_the_true_lobe_recovers_rho_d_from_observations_that_cannot_measure_the_lobe():
    # every observation far from the mirror direction but for one: the joint fit cannot pin the lobe down, the
    # albedo still follows from the point's own observations once a lobe is given
    from estimation.local import diffuse_given_lobe
    rng = np.random.default_rng(4)
    n, p = 200, 4
    theta_r = np.radians(rng.uniform(25, 50, (p, n)))
    obs = make_obs(rng.uniform(0.4, 1.0, (p, n)), theta_r, rng.uniform(0.5, 1.0, n))
    rd, rs, sg = truth(n, rho_s=0.3, sigma=0.3)
    img = render(obs, rd, rs, sg, QUIET, noise=False)
    got, reduced, n_obs = diffuse_given_lobe(obs, img, QUIET, LocalConfig(), rs, sg)
    np.testing.assert_allclose(got, rd, rtol=1e-6)
    assert (n_obs == p).all() and (reduced < 1e-6).all()
    wrong, reduced_wrong, _ = diffuse_given_lobe(obs, img, QUIET, LocalConfig(), np.zeros_like(rs), sg)
    assert (wrong.mean(axis=1) > rd.mean(axis=1)).all() and (reduced_wrong > 1).all()   # no lobe: albedo inflated


def test_diffuse_given_a_lobe_is_finite_without_usable_observations():
    from estimation.local import diffuse_given_lobe
    obs = make_obs(np.zeros((2, 3)), np.zeros((2, 3)), np.ones(3))
    got, reduced, n_obs = diffuse_given_lobe(obs, np.zeros((2, 3, 3)), SENSOR, LocalConfig(), np.zeros((3, 3)),
                                             np.full(3, 0.1))
    assert np.isfinite(got).all() and (n_obs == 0).all() and np.isinf(reduced).all()
