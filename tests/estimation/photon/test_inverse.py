"""Method III's solvers (estimation/photon/inverse.py): the forward model's knobs, the two variants' records."""

import dataclasses

import numpy as np
import pytest

from estimation.core.observe import observation_geometry
from estimation.core.rig import RigConfig
from estimation.core.states import ESTIMATED
from estimation.core.surface import range_to_mesh
from estimation.local import LocalConfig
from estimation.photon.forward import PhotonMapConfig, build_photon_model
from estimation.photon.inverse import PhotonConfig, estimate_photon
from sim.render import Renderer, RenderSettings
from sim.scenes import get_scene
from sim.sensor import expose

RIG = RigConfig(n_rows=32, n_cols=32)
LAMPS = np.array([17, 29])


def test_photon_map_takes_the_scans_bins_and_stride():
    cfg = PhotonConfig(photons=5000, column_bins=0, gather_stride=0, gap_cap=2.0, seed=7)
    assert cfg.photon_map(512) == PhotonMapConfig(photons=5000, bins=512, max_reflections=cfg.max_reflections,
                                                  radius=cfg.radius, cos_compat=cfg.cos_compat,
                                                  open_rays=cfg.open_rays, area_samples=cfg.area_samples, seed=7,
                                                  stride=4, gap_cap=2.0)
    assert PhotonConfig(column_bins=16, gather_stride=2).photon_map(64).bins == 16
    assert PhotonConfig(column_bins=16, gather_stride=2).photon_map(64).stride == 2


def test_build_photon_model_takes_its_options_by_keyword_only():
    with pytest.raises(TypeError):
        build_photon_model(None, None, None, RIG, LAMPS, None, None, PhotonConfig().photon_map(32))


@pytest.fixture(scope="module")
def fold():
    """vfold at 32x32 under two lamps (captures without noise), its observations, a photon model and a flat start."""
    r = Renderer(get_scene("vfold"), RIG)
    mesh = range_to_mesh(r.range_image(), RIG)
    obs = observation_geometry(mesh, RIG, lamps=LAMPS)
    images = np.stack([expose(r.capture([p], RenderSettings(bounces=2, spp=4, seed=1)), RIG.sensor, None)
                       .reshape(-1, 3)[obs.pixels] for p in LAMPS])
    n = len(obs.pixels)
    start = (np.full((n, 3), 0.5), np.full((n, 3), 0.05), np.full(n, 0.1))
    cfg = PhotonConfig(photons=5000, max_iterations=2, joint_iterations=2)
    model = build_photon_model(mesh, mesh.pixel_vertex.reshape(-1)[obs.pixels], obs.view, RIG, obs.lamps,
                               RIG.intensity * RIG.lamp_gains[obs.lamps], start, config=cfg.photon_map(RIG.n_cols))
    states = (np.full(n, ESTIMATED, np.uint32), np.full(n, ESTIMATED, np.uint32), np.zeros(n, np.uint32))
    return obs, images, model, start, states, cfg


def run(fold, variant):
    obs, images, model, start, states, cfg = fold
    seen = []
    res = estimate_photon(obs, images, RIG.sensor, model, start, states, dataclasses.replace(cfg, variant=variant),
                          LocalConfig(variant="robust"), (RIG.n_rows, RIG.n_cols),
                          on_iteration=lambda k, err, _t: seen.append((k, err)))
    return res, seen


def test_paper_variant_runs_max_iterations_and_reports_each_to_the_callback(fold):
    res, seen = run(fold, "paper")
    assert [it["iteration"] for it in res.iterations] == [0, 1, 2]
    assert seen == [(it["iteration"], it["error"]) for it in res.iterations]
    errs = np.array([it["error"] for it in res.iterations])
    assert res.best_iteration.max() <= 2 and np.isfinite(errs).all()


def test_joint_variant_keeps_its_last_iterate_for_every_point(fold):
    res, seen = run(fold, "joint")
    last = res.iterations[-1]["iteration"]
    assert 1 <= last <= 2 and (res.best_iteration == last).all()
    assert seen == [(it["iteration"], it["error"]) for it in res.iterations]
    chi2 = [it["chi2"] for it in res.iterations]
    assert all(b <= a for a, b in zip(chi2, chi2[1:], strict=False))


def test_lobe_fill_grows_its_window_past_a_few_odd_lobes():
    # row 0 is unmeasured; its window (rows 0-2) holds two odd broad lobes and one good one; row 3 holds many good
    # lobes. The median of the three would be odd; the grown window's median of the nearest 8 is the good lobe.
    from estimation.photon.inverse import neighbour_fill
    shape = (8, 16)
    pixels = np.arange(8 * 16)
    values = np.zeros((len(pixels), 2))
    source = np.zeros(len(pixels), bool)
    for col, lobe in ((2, (0.09, 0.5)), (8, (0.10, 0.55)), (12, (0.25, 0.12))):
        values[2 * 16 + col], source[2 * 16 + col] = lobe, True
    values[3 * 16:4 * 16], source[3 * 16:4 * 16] = (0.25, 0.12), True
    out, filled = neighbour_fill(values, source, pixels, shape, 3, 8, 2)
    assert filled[:16].all()
    assert np.allclose(out[:16], (0.25, 0.12))


def test_lobe_fill_leaves_a_window_with_too_few_sources_even_when_grown():
    from estimation.photon.inverse import neighbour_fill
    shape = (6, 8)
    pixels = np.arange(6 * 8)
    values = np.full((len(pixels), 2), -1.0)
    source = np.zeros(len(pixels), bool)
    values[[5, 40]], source[[5, 40]] = (0.2, 0.1), True
    out, filled = neighbour_fill(values, source, pixels, shape, 3, 8, 2)
    assert not filled.any() and np.array_equal(out, values)


def test_material_lobe_fill_takes_the_lobe_of_the_points_albedo_cluster():
    from estimation.photon.inverse import fill_lobes
    n = 40
    albedo = np.vstack([np.tile([0.6, 0.1, 0.1], (20, 1)), np.tile([0.2, 0.2, 0.6], (20, 1))])
    spec = np.vstack([np.tile([0.4, 0.4, 0.4, 0.05], (20, 1)), np.tile([0.1, 0.1, 0.1, 0.3], (20, 1))])
    source = np.ones(n, bool)
    source[[5, 30]] = False
    spec[[5, 30]] = [9.0, 9.0, 9.0, 9.0]                                # whatever the initial method gave
    out, filled = fill_lobes(spec, source, np.arange(n), (1, n), PhotonConfig(lobe_fill="material", materials=2),
                             albedo)
    assert filled.tolist() == [i in (5, 30) for i in range(n)]
    np.testing.assert_allclose(out[5], [0.4, 0.4, 0.4, 0.05])
    np.testing.assert_allclose(out[30], [0.1, 0.1, 0.1, 0.3])


def test_hybrid_lobe_fill_takes_the_neighbours_where_enough_are_near_and_the_material_elsewhere():
    from estimation.photon.inverse import fill_lobes
    shape = (12, 10)
    pixels = np.arange(120)
    albedo = np.tile([0.5, 0.3, 0.1], (120, 1))
    spec = np.tile([0.4, 0.4, 0.4, 0.3], (120, 1))       # rows 2-4 (and the material's median): this lobe
    spec[:20] = [0.2, 0.2, 0.2, 0.1]                       # rows 0-1: another, near pixel 3
    source = np.zeros(120, bool)
    source[:50] = True
    source[[3, 95]] = False                                # row 0: 8 lobes within 2 rows; row 9: none
    spec[[3, 95]] = 9.0
    out, filled = fill_lobes(spec, source, pixels, shape, PhotonConfig(lobe_fill="hybrid", materials=1), albedo)
    assert filled[3] and filled[95] and not filled[source].any()
    np.testing.assert_allclose(out[3], [0.2, 0.2, 0.2, 0.1])     # the neighbours' median
    np.testing.assert_allclose(out[95], [0.4, 0.4, 0.4, 0.3])    # its (only) material's median
