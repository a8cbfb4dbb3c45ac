"""The Lensch-style uncertainty planner: Jacobian of eq. 1, Fisher information, greedy by predicted sd."""

import dataclasses

import numpy as np
import pytest

from estimation.core.brdf import reflected_radiance
from estimation.core.noise import noise_sd
from estimation.core.observe import observation_geometry
from estimation.core.rig import RigConfig
from estimation.core.surface import range_to_mesh
from estimation.planning.uncertainty import (
    UncertaintyConfig,
    covariance_after,
    greedy_uncertainty,
    model_value_and_jacobian,
    observation_factors,
    predicted_sd,
    rank_one_diagonal,
    sd_image,
    sd_of,
    symmetric_inverse,
)
from sim.render import Renderer
from sim.scenes import get_scene

CFG = UncertaintyConfig()


def full(tri: np.ndarray) -> np.ndarray:
    """[..., 6] upper triangles -> [..., 3, 3]."""
    i, j = np.triu_indices(3)
    out = np.zeros(tri.shape[:-1] + (3, 3))
    out[..., i, j] = tri
    out[..., j, i] = tri
    return out


def test_jacobian_matches_finite_differences_of_eq1():
    rng = np.random.default_rng(0)
    cos_d, cos_v, theta_r = rng.uniform(0.2, 1, 50), rng.uniform(0.2, 1, 50), rng.uniform(0, 0.5, 50)
    e = rng.uniform(5, 15, 50)
    p = np.array([0.4, 0.3, 0.1])

    def model(q):
        return e * reflected_radiance(cos_d, cos_v, theta_r, q[0], q[1], q[2])[..., 0]

    value, jac = model_value_and_jacobian(e, cos_d, cos_v, theta_r, *p)
    np.testing.assert_allclose(value, model(p), rtol=1e-12)
    for k in range(3):
        h = np.zeros(3)
        h[k] = 1e-6
        np.testing.assert_allclose(jac[:, k], (model(p + h) - model(p - h)) / 2e-6, rtol=1e-6, atol=1e-8)


def test_symmetric_inverse_and_rank_one_update_match_numpy():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(20, 3, 3))
    spd = a @ a.transpose(0, 2, 1) + np.eye(3)
    tri = spd[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]]
    np.testing.assert_allclose(full(symmetric_inverse(tri)), np.linalg.inv(spd), rtol=1e-10, atol=1e-12)
    w = rng.normal(size=(20, 3))
    direct = np.linalg.inv(spd + w[:, :, None] * w[:, None, :])
    diag = rank_one_diagonal(symmetric_inverse(tri), w)
    np.testing.assert_allclose(diag, np.diagonal(direct, axis1=1, axis2=2), rtol=1e-9)


def test_diffuse_only_observations_give_the_closed_form_rho_d_sd():
    sensor = RigConfig().sensor
    e, cos_d = np.array([[11.0], [9.0]]), np.array([[0.8], [0.6]])       # two lamps, one point
    value = e * CFG.rho_d / np.pi * cos_d
    info = ((e * cos_d / np.pi) ** 2 / noise_sd(value, sensor) ** 2).sum()
    expect = 1 / np.sqrt(1 / CFG.sd_rho_d**2 + info)
    factors = np.zeros((2, 1, 3), np.float32)
    factors[:, 0, 0] = (e * cos_d / np.pi / noise_sd(value, sensor))[:, 0] * CFG.sd_rho_d
    sd = predicted_sd(factors, np.array([0, 1]), CFG)
    assert sd[0, 0] == pytest.approx(expect, rel=1e-5)
    assert sd[0, 1] == pytest.approx(CFG.sd_rho_s, rel=1e-9) and sd[0, 2] == pytest.approx(CFG.sd_sigma, rel=1e-9)


@pytest.fixture(scope="module")
def sphere_factors():
    rig = RigConfig(n_rows=48, n_cols=48)
    obs = observation_geometry(range_to_mesh(Renderer(get_scene("sphere"), rig).range_image(), rig), rig)
    return rig, obs, observation_factors(obs, rig.sensor, CFG)


def test_unlit_observations_carry_no_information(sphere_factors):
    _, obs, factors = sphere_factors
    assert not factors[~obs.visible].any()
    assert np.isfinite(factors).all()


def test_predicted_sd_never_exceeds_the_prior_and_falls_with_more_lamps(sphere_factors):
    _, _, factors = sphere_factors
    few, many = predicted_sd(factors, np.array([29]), CFG), predicted_sd(factors, np.arange(60), CFG)
    assert (few <= CFG.prior_sd + 1e-12).all()
    assert (many <= few + 1e-9).all()
    assert np.median(many[:, 0]) < 0.1 * CFG.sd_rho_d


def test_greedy_pick_lowers_the_summed_sd_most(sphere_factors):
    _, obs, factors = sphere_factors
    sub = factors[::6]                         # 10 candidate lamps
    sel = greedy_uncertainty(sub, obs.lamps[::6], dataclasses.replace(CFG, max_lamps=3, stop_fraction=0.0))
    chosen: list[int] = []
    for row in sel.rows.tolist():
        totals = {p: sd_of(covariance_after(sub[chosen + [p]])).sum() for p in range(len(sub)) if p not in chosen}
        assert totals[row] == pytest.approx(min(totals.values()), rel=1e-4)
        chosen.append(row)
    assert np.all(np.diff(sel.scores) < 0)


def test_greedy_stops_when_the_gain_falls_below_the_fraction(sphere_factors):
    _, obs, factors = sphere_factors
    sel = greedy_uncertainty(factors, obs.lamps, dataclasses.replace(CFG, stop_fraction=0.01, max_lamps=0))
    assert 0 < len(sel.rows) < 60
    assert np.all(-np.diff(sel.scores) >= 0.01 * sel.scores[0])


def test_sd_image_puts_points_on_their_pixels():
    sd = np.arange(6.0).reshape(2, 3)
    img = sd_image(np.array([1, 5]), sd, (2, 3))
    np.testing.assert_array_equal(img[0, 1], sd[0])
    np.testing.assert_array_equal(img[1, 2], sd[1])
    assert np.isnan(img[0, 0]).all()
