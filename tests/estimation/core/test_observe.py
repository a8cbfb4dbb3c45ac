"""Observation geometry and pixel classes (eqs. 2-4) on hand-checkable scenes."""

import numpy as np
import pytest

from estimation.core.observe import NOT_VISIBLE, T_BOTH, T_DIFF, T_NONE, observation_geometry
from estimation.core.raycast import RayCaster
from estimation.core.rig import RigConfig, lamp_positions
from estimation.core.surface import range_to_mesh
from sim.render import Renderer
from sim.scenes import get_scene

CENTRE, RADIUS = np.array([0.0, 0.0, 0.15]), 0.10


def observe_scene(name: str, n: int, shadows=None):
    """Scene, rig and observations at n x n."""
    rig = RigConfig(n_rows=n, n_cols=n)
    scene = get_scene(name)
    mesh = range_to_mesh(Renderer(scene, rig).range_image(), rig)
    return scene, rig, observation_geometry(mesh, rig, shadows=shadows)


@pytest.fixture(scope="module")
def sphere():
    return observe_scene("sphere", 64)


def closed_form_theta_r(obs, rig):
    """theta_r from the analytic sphere normal (p - c)/R and the lamp positions of RIG.md, [P, N] radians."""
    normals = (obs.points - CENTRE) / np.linalg.norm(obs.points - CENTRE, axis=1, keepdims=True)
    lamp = lamp_positions(rig)[obs.lamps][:, obs.pixels % rig.n_cols]
    l_dir = lamp - obs.points[None]
    l_dir /= np.linalg.norm(l_dir, axis=-1, keepdims=True)
    h = l_dir + obs.view[None]
    h /= np.linalg.norm(h, axis=-1, keepdims=True)
    return np.arccos(np.clip(np.einsum("nk,pnk->pn", normals, h), -1, 1)), normals


def test_sphere_theta_r_matches_closed_form_within_half_a_degree(sphere):
    _, rig, obs = sphere
    theta, _ = closed_form_theta_r(obs, rig)
    inner = obs.interior              # the first and last rows' one-sided normals are a few degrees off
    assert inner.mean() > 0.9
    assert np.degrees(np.abs(obs.theta_r[:, inner] - theta[:, inner])).max() < 0.5


def test_sphere_classes_agree_with_closed_form_away_from_the_thresholds(sphere):
    _, rig, obs = sphere
    theta, normals = closed_form_theta_r(obs, rig)
    lamp = lamp_positions(rig)[obs.lamps][:, obs.pixels % rig.n_cols]
    lit = np.einsum("nk,pnk->pn", normals, lamp - obs.points[None]) > 0
    expect = np.where(lit, T_NONE, NOT_VISIBLE)
    expect[lit & (theta > rig.theta_th1)] = T_DIFF
    expect[lit & (theta <= rig.theta_th2)] = T_BOTH
    margin = np.radians(0.5)
    clear = ((np.abs(theta - rig.theta_th1) > margin) & (np.abs(theta - rig.theta_th2) > margin)
             & (np.abs(np.einsum("nk,pnk->pn", normals, lamp - obs.points[None])) > 0.01) & obs.interior[None])
    assert clear.mean() > 0.85
    np.testing.assert_array_equal(obs.cls[clear], expect[clear])
    assert {T_DIFF, T_BOTH, T_NONE} <= set(np.unique(obs.cls[clear]).tolist())


@pytest.mark.parametrize("name", ["sphere", "vase"])
def test_convex_scenes_skip_shadow_rays_and_have_no_shadows(name):
    _, _, auto = observe_scene(name, 64)
    _, _, forced = observe_scene(name, 64, shadows=True)
    assert auto.shadows_skipped and auto.shadow_rays == 0 and not auto.shadowed.any()
    assert not forced.shadows_skipped and forced.shadow_rays > 0
    assert forced.shadowed.sum() == 0


@pytest.fixture(scope="module")
def vfold():
    return observe_scene("vfold", 96)


def test_vfold_shadows_are_cast_by_the_other_face(vfold):
    _, rig, obs = vfold
    assert not obs.shadows_skipped
    p_i, n_i = np.nonzero(obs.shadowed)
    pts = obs.points[n_i]
    lamp = lamp_positions(rig)[obs.lamps[p_i], obs.pixels[n_i] % rig.n_cols]

    def above_upper(q):      # the upper face lies in z = x + 0.20, the lower one in z = -x + 0.10 (sim/scenes.py)
        return q[:, 2] - q[:, 0] - 0.20 > 0

    def above_lower(q):
        return q[:, 2] + q[:, 0] - 0.10 > 0

    on_lower = np.abs(pts[:, 2] + pts[:, 0] - 0.10) < 2e-3
    on_upper = np.abs(pts[:, 2] - pts[:, 0] - 0.20) < 2e-3
    assert on_lower.sum() > 5 and on_upper.sum() > 5
    hidden = (on_lower & (above_upper(pts) != above_upper(lamp))) | (on_upper & (above_lower(pts) != above_lower(lamp)))
    away = (pts[:, 0] > -0.04) & (np.abs(pts[:, 1]) < 0.08)   # 1 cm from the fold line, 2 cm from the ends
    assert away.sum() > 5
    assert hidden[away].all()


@pytest.mark.parametrize("name", ["vfold", "duck"])
def test_shadowed_observations_are_occluded_in_the_true_scene(name):
    scene, rig, obs = observe_scene(name, 96)
    p_i, n_i = np.nonzero(obs.shadowed)
    assert len(p_i) > 20
    lamp = lamp_positions(rig)[obs.lamps[p_i], obs.pixels[n_i] % rig.n_cols]
    d = lamp - obs.points[n_i]
    dist = np.linalg.norm(d, axis=1)
    d /= dist[:, None]
    truth = RayCaster(np.asarray(scene.mesh.vertices), np.asarray(scene.mesh.faces))
    origin = obs.points[n_i] + 1e-4 * (obs.normals[n_i] + d)
    assert truth.occluded(origin, d, dist - 2e-4).mean() > 0.95


def test_float32_geometry_matches_float64_formulas(sphere):
    _, rig, obs = sphere
    lamp = lamp_positions(rig)[obs.lamps][:, obs.pixels % rig.n_cols]
    to_lamp = lamp - obs.points[None]
    d2 = np.einsum("pnk,pnk->pn", to_lamp, to_lamp)
    l_dir = to_lamp / np.sqrt(d2)[..., None]
    h = l_dir + obs.view[None]
    h /= np.linalg.norm(h, axis=-1, keepdims=True)
    theta = np.arccos(np.clip(np.einsum("nk,pnk->pn", obs.normals, h), -1, 1))
    np.testing.assert_allclose(obs.irradiance, rig.intensity / d2, rtol=1e-6)
    np.testing.assert_allclose(obs.cos_d, np.einsum("nk,pnk->pn", obs.normals, l_dir), atol=1e-6)
    np.testing.assert_allclose(obs.theta_r, theta, atol=2e-6)
