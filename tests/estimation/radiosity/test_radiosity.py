"""Radiosity on patches: the derived scale between the models, eq. 9, the corrections, the guarded solve."""

import numpy as np
import pytest
import scipy.sparse as sp

from estimation.core.observe import observation_geometry
from estimation.core.rig import RigConfig
from estimation.core.surface import range_to_mesh
from estimation.radiosity.interreflection import observed_interreflection, patch_mean_albedo, radiosity_scene
from estimation.radiosity.patches import grid_patches
from estimation.radiosity.solve import (
    RadiosityConfig,
    RadiosityConfigError,
    interreflection_subtracted,
    observed_albedo,
    radiosity_config_from_dict,
    ratio_corrected,
    solve_radiosity,
)
from sim.render import Renderer, RenderSettings
from sim.scenes import get_scene


def two_patches(f: float) -> sp.csr_matrix:
    """Two patches that see each other with form factor f (and nothing else)."""
    return sp.csr_matrix(np.array([[0.0, f], [f, 0.0]]))


def test_radiosity_albedo_of_a_direct_lit_surface_is_rho_d_with_no_tuned_factor():
    """B = pi L (Lambert) and E = Y cos/D^2 give eq. 9's rho = the model's rho_d: the scale is derived, = 1."""
    rig = RigConfig(n_rows=48, n_cols=48)
    renderer = Renderer(get_scene("sphere"), rig)
    lamps = np.array([17, 29])
    mesh = range_to_mesh(renderer.range_image(), rig)
    obs = observation_geometry(mesh, rig, lamps=lamps)
    patches = grid_patches(mesh)
    scene = radiosity_scene(mesh, obs, rig, patches, sp.csr_matrix((patches.n, patches.n)), 4.0, "none")
    captures = [renderer.capture([int(p)], RenderSettings(spp=1, bounces=0)) for p in lamps]
    radiance = np.stack([c.reshape(-1, 3)[scene.pixels] for c in captures])
    # the sphere's lobe would enter B: compare at observations far from the mirror direction only
    inter = observed_interreflection(scene, radiance, RadiosityConfig(per_column="none"))
    truth = renderer.truth()[0].reshape(-1, 3)[obs.pixels]
    far = (obs.theta_r > np.radians(40)) & (obs.cos_d > 0.3) & obs.interior[None]
    ratio = inter.albedo[far] / truth[np.nonzero(far)[1]]
    assert far.sum() > 50
    assert np.abs(np.median(ratio) - 1) < 0.01


def test_eq9_on_a_diffuse_observation_divides_the_interreflection_out():
    rho, g, h = 0.7, np.array([[2.0]]), np.array([[[0.5, 1.0, 0.0]]])
    radiance = rho / np.pi * (g[..., None] + h)
    corrected = ratio_corrected(radiance, g, h)
    assert np.allclose(corrected, rho / np.pi * g[..., None])
    assert np.allclose(interreflection_subtracted(radiance, np.full((1, 3), rho), h), corrected)
    b = np.pi * radiance[0]
    assert np.allclose(observed_albedo(b, g[0], h[0]), rho)


def test_forward_solve_of_two_facing_patches_matches_the_closed_form():
    f, rho, e = 0.6, 0.8, np.array([1.0, 0.25])
    sol = solve_radiosity(two_patches(f), (rho * e)[:, None].repeat(3, 1), np.full((2, 3), rho), tol=1e-10)
    k = rho * f
    b1 = rho * (e[0] + k * e[1]) / (1 - k * k)
    b2 = rho * (e[1] + k * e[0]) / (1 - k * k)
    assert sol.converged and sol.method == "fixed-point" and sol.iterations > 1
    assert sol.residual < 1e-9
    assert np.allclose(sol.radiosity[:, 0], [b1, b2], rtol=1e-8)
    assert not sol.untrusted.any()


def test_a_slow_fixed_point_hands_over_to_gmres():
    f, rho = 0.9999, 0.9999
    sol = solve_radiosity(two_patches(f), np.full((2, 3), 0.5), np.full((2, 3), rho), tol=1e-8, max_iter=20)
    assert sol.method == "gmres" and sol.converged and sol.residual < 1e-7
    assert np.allclose(sol.radiosity, 0.5 / (1 - rho * f), rtol=1e-6)


def test_an_albedo_above_one_in_a_closed_cavity_is_flagged_not_diverged():
    # rho f = 1.14 > 1: the series diverges and the linear solution is negative (energy created)
    sol = solve_radiosity(two_patches(0.95), np.full((2, 3), 1.0), np.full((2, 3), 1.2), tol=1e-8, max_iter=50)
    assert not sol.converged and sol.method == "single-bounce"
    assert np.isfinite(sol.radiosity).all() and (sol.radiosity >= 0).all()
    assert sol.untrusted.all()
    assert sol.iterations > 0


def test_radiosity_config_rejects_bad_values_naming_the_key():
    with pytest.raises(RadiosityConfigError, match="radiosity.per_column"):
        radiosity_config_from_dict({"per_column": "exact"})
    with pytest.raises(RadiosityConfigError, match="radiosity.rays_per_patch"):
        radiosity_config_from_dict({"rays_per_patch": 0})
    with pytest.raises(RadiosityConfigError, match="unknown key radiosity.rays"):
        radiosity_config_from_dict({"rays": 8})
    with pytest.raises(RadiosityConfigError, match="radiosity.cache"):
        radiosity_config_from_dict({"cache": 1})
    with pytest.raises(RadiosityConfigError, match="radiosity.lobe_rho_d"):
        radiosity_config_from_dict({"lobe_rho_d": "both"})
    assert radiosity_config_from_dict({"tol": 1e-5, "cache": False}) == RadiosityConfig(tol=1e-5, cache=False)


def edge_row():
    """Six vertices along a line, each the mean of its two patches (ends: one), albedo 0.2 | 0.8 at a texture edge
    between patches 2 and 3, with 2 % noise on the patch albedos."""
    rows = [0, 1, 1, 2, 2, 3, 3, 4, 4, 5]
    cols = [0, 0, 1, 1, 2, 2, 3, 3, 4, 4]
    op = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(6, 5))
    op = sp.diags(1 / np.asarray(op.sum(axis=1)).ravel()) @ op
    noise = 1 + 0.02 * np.array([1, -1, 1, -1, 1])[:, None]
    patch = np.array([0.2, 0.2, 0.2, 0.8, 0.8])[:, None] * noise * np.ones((1, 3))
    own = np.array([0.2, 0.2, 0.2, 0.8, 0.8, 0.8])[:, None] * np.ones((1, 3))
    return op.tocsr(), patch, own


def test_patch_rule_blurs_a_texture_edge_and_the_edge_rule_keeps_it():
    op, patch, own = edge_row()
    lit = np.ones_like(patch)
    blurred = patch_mean_albedo(op, patch, lit, None, 0.1)
    kept = patch_mean_albedo(op, patch, lit, own, 0.1)
    assert blurred[3, 0] == pytest.approx((patch[2, 0] + patch[3, 0]) / 2)    # the paper's mean across the edge
    assert np.abs(kept[:, 0] / own[:, 0] - 1).max() < 0.021                   # each side keeps its own albedo
    assert abs(kept[1, 0] - 0.2) < 0.0021                                     # and noise is still averaged


def test_edge_rule_ignores_unlit_patches():
    op, patch, own = edge_row()
    lit = np.ones_like(patch)
    lit[0] = 0.0
    kept = patch_mean_albedo(op, patch, lit, own, 0.1)
    assert kept[1, 0] == pytest.approx(patch[1, 0])
    assert np.array_equal(kept[0], own[0])        # no lit patch: the vertex's own value
