"""The photon-mapping forward model (estimation/photon/forward.py) against the path-tracing simulator."""

import numpy as np
import pytest

from estimation.core.observe import observation_geometry
from estimation.core.rig import RigConfig, lamp_positions
from estimation.core.surface import range_to_mesh
from estimation.photon.forward import (
    PhotonMapConfig,
    build_photon_model,
    column_bins,
    indirect_irradiance,
    indirect_radiance,
    lamp_position_at,
    model_powers,
    photon_powers,
    restrict_gather,
    specular_gather,
)
from sim.render import Lights, Renderer, RenderSettings, trace_indirect
from sim.scenes import get_scene, scanned_surface_scene

RIG = RigConfig(n_rows=64, n_cols=64)
LAMP = 29
BLOCK = 4


def grid_scene(mesh, params, point_vertex):
    """The scanned grid mesh as a simulator scene with the true reflectance, one-sided like the photon model."""
    vp = np.full(len(mesh.vertices), -1)
    vp[point_vertex] = np.arange(len(point_vertex))
    return scanned_surface_scene(mesh.vertices, mesh.faces, mesh.normals, params, vp)


@pytest.fixture(scope="module")
def fold():
    """vfold at 64x64: the scan, its observation geometry, true parameters per point, a simulated indirect term."""
    r0 = Renderer(get_scene("vfold"), RIG)
    mesh = range_to_mesh(r0.range_image(), RIG)
    obs = observation_geometry(mesh, RIG, lamps=np.array([LAMP]))
    truth = r0.truth()
    px = obs.pixels
    params = (truth[0].reshape(-1, 3)[px], truth[1].reshape(-1, 3)[px], truth[2].reshape(-1)[px])
    pv = mesh.pixel_vertex.reshape(-1)[px]
    sim = Renderer(grid_scene(mesh, params, pv), RIG)
    ref = (sim.capture([LAMP], RenderSettings(bounces=3, spp=384, seed=11))
           - sim.capture([LAMP], RenderSettings(bounces=0))).reshape(-1, 3)[px]
    return {"mesh": mesh, "obs": obs, "params": params, "pv": pv, "ref": ref}


def photon_indirect(f, photons, seed=0, bins=16):
    obs, params = f["obs"], f["params"]
    config = PhotonMapConfig(photons=photons, bins=bins, max_reflections=3, radius=0.008, cos_compat=0.5,
                             open_rays=16, area_samples=100, seed=seed)
    model = build_photon_model(f["mesh"], f["pv"], obs.view, RIG, obs.lamps, np.ones(1), params, config=config)
    powers = model_powers(model, params)
    e = indirect_irradiance(model.gather, powers)
    s = specular_gather(model.gather, powers, params[2])
    return indirect_radiance(e, s, obs.cos_v, params[0], params[1])[0], model


def blocks(f, values):
    """Mean of the summed RGB over 4x4 pixel blocks (the indirect term is smooth; single pixels are noise)."""
    px = f["obs"].pixels
    nb = RIG.n_cols // BLOCK
    bid = (px // RIG.n_cols // BLOCK) * nb + (px % RIG.n_cols) // BLOCK
    cnt = np.maximum(np.bincount(bid, minlength=nb * nb), 1)
    return np.bincount(bid, weights=values.sum(axis=1), minlength=nb * nb) / cnt


def block_error(f, values):
    b_ref, b = blocks(f, f["ref"]), blocks(f, values)
    sig = b_ref > 0.1 * b_ref.max()
    return np.sqrt(np.mean((b[sig] - b_ref[sig]) ** 2)) / b_ref[sig].mean(), b[sig].sum() / b_ref[sig].sum()


def test_indirect_term_matches_the_simulator_on_the_scanned_surface(fold):
    # 3.2 M photons: the total's own noise is then 0.4 % (at 800 000 it is 1.5 %: photon seeds 0-3 gave 1.033 to
    # 1.057 against this reference, 1.038 on average against a 4x longer one; docs/photon.md)
    ind, _ = photon_indirect(fold, 3_200_000)
    rms, ratio = block_error(fold, ind)
    assert abs(ratio - 1) < 0.05          # total indirect light within 5 % (the 384-spp reference: ~1.5 %); 1.019
    assert rms < 0.20                     # 4x4-block RMS within 20 % of the mean (peaked fold, noisy reference); 0.11


def test_indirect_error_falls_with_photon_count(fold):
    errs = [block_error(fold, photon_indirect(fold, n)[0])[0] for n in (50_000, 800_000)]
    assert errs[1] < 0.7 * errs[0]


def test_same_seed_same_photons(fold):
    a, ma = photon_indirect(fold, 50_000, seed=3)
    b, mb = photon_indirect(fold, 50_000, seed=3)
    c, _ = photon_indirect(fold, 50_000, seed=4)
    assert np.array_equal(a, b) and np.array_equal(ma.paths.position, mb.paths.position)
    assert not np.array_equal(a, c)


def test_first_reflection_powers_are_linear_in_albedo(fold):
    _, model = photon_indirect(fold, 50_000)
    rho_d, rho_s, sigma = fold["params"]
    first = model.paths.level == 1
    p1 = photon_powers(model.paths, (rho_d, rho_s, sigma))[first]
    p2 = photon_powers(model.paths, (0.5 * rho_d, rho_s, sigma))[first]
    np.testing.assert_allclose(p2, 0.5 * p1, rtol=1e-12)


def test_one_bin_per_column_is_exact():
    b0, b1, t = column_bins(64, 64)
    assert (t == 0).all() and (b0 == np.arange(64)).all()
    np.testing.assert_allclose(lamp_position_at(RIG, 17, 2 * np.pi * 5 / 64), lamp_positions(RIG)[17, 5], atol=1e-12)


def test_binning_error_against_the_simulator():
    """Same-seed simulator renders (identical paths) with the lamp at every column's own position and with the
    photon model's approximation, linear interpolation between 16 bin angles: the difference is the binning
    error alone (docs/photon.md)."""
    r = Renderer(get_scene("vfold"), RIG)
    hits = r._hits()
    wo = -r._dirs[r._hit_idx]
    cols = r._hit_idx % RIG.n_cols
    b0, b1, t = column_bins(RIG.n_cols, 16)
    settings = RenderSettings(bounces=3, spp=16, seed=2)

    def at(pos):
        return trace_indirect(r.tracer, hits, wo, r._mats, Lights(pos[:, None, :], np.ones(1)), settings)

    exact = at(lamp_positions(RIG)[LAMP][cols])
    bins = np.stack([lamp_position_at(RIG, LAMP, 2 * np.pi * b / 16) for b in range(16)])
    approx = (1 - t[cols])[:, None] * at(bins[b0[cols]]) + t[cols][:, None] * at(bins[b1[cols]])
    rel = np.abs(approx.sum() - exact.sum()) / exact.sum()
    rms = np.sqrt(np.mean((approx - exact) ** 2)) / exact.mean()
    assert rel < 0.015 and rms < 0.04        # measured: 1.0 % and 2.2 % (16 bins); 32 bins: 0.2 %, 0.55 %


def test_convex_sphere_has_no_interreflection():
    rig = RigConfig(n_rows=32, n_cols=32)
    r = Renderer(get_scene("sphere"), rig)
    mesh = range_to_mesh(r.range_image(), rig)
    obs = observation_geometry(mesh, rig, lamps=np.array([LAMP]))
    n = len(obs.pixels)
    params = (np.full((n, 3), 0.5), np.full((n, 3), 0.2), np.full(n, 0.1))
    config = PhotonMapConfig(photons=10_000, bins=8, max_reflections=3, radius=0.01, cos_compat=0.5, open_rays=8,
                             area_samples=50, seed=0)
    model = build_photon_model(mesh, mesh.pixel_vertex.reshape(-1)[obs.pixels], obs.view, rig, obs.lamps,
                               np.ones(1), params, config=config)
    assert not model.interreflection and len(model.paths) == 0
    assert not indirect_irradiance(model.gather, np.zeros((0, 3))).any()


def test_restricted_gather_gives_the_kept_points_their_values_and_the_others_none(fold):
    _, model = photon_indirect(fold, 20_000)
    params = fold["params"]
    powers = model_powers(model, params)
    keep = np.zeros(len(params[2]), bool)
    keep[::3] = True
    sub = restrict_gather(model.gather, keep)
    full, part = specular_gather(model.gather, powers, params[2]), specular_gather(sub, powers, params[2])
    assert sub.kernel.nnz < 0.5 * model.gather.kernel.nnz
    np.testing.assert_allclose(part[:, keep], full[:, keep], rtol=1e-6, atol=0)
    assert not part[:, ~keep].any() and full[:, ~keep].any()
