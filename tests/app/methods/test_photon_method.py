"""Method III (inverse photon mapping) in the pipeline, on simulated sessions with ground truth."""

import dataclasses
import json

import numpy as np
import pytest

from app.acquisition.simulate import SimOptions, simulate_session, simulated_capture
from app.cli.main import main
from app.methods.photon import photon_model
from app.methods.pipeline import EstimationConfig, estimate_session, load_estimation_config
from app.methods.prepared import at_points, prepare
from app.session.store import Session
from estimation.core.rig import RigConfig
from estimation.core.states import ESTIMATED, NOTE_DIVERGED, NOTE_LOBE_FROM_NEIGHBOURS, NOTE_MISFIT, diffuse_state
from estimation.core.surface import range_to_mesh
from estimation.local import LocalConfig, usable_observations
from estimation.photon.inverse import PhotonConfig, PhotonConfigError, estimate_photon, photon_config_from_dict
from sim.render import Renderer
from sim.scenes import get_scene, scanned_surface_scene

FOLD_LAMPS = (17, 29, 41, 5, 53)


def config(**photon) -> EstimationConfig:
    """Method I and II with the robust (all-observation) fit, method III as given."""
    return EstimationConfig(local=LocalConfig(variant="robust"), photon=PhotonConfig(**photon))


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    root = tmp_path_factory.mktemp("photon")
    made = {}

    def get(scene, n, lamps, spp):
        key = (scene, n, lamps, spp)
        if key not in made:
            made[key] = simulate_session(root / f"{scene}-{n}-{len(lamps)}", scene, list(lamps),
                                         RigConfig(n_rows=n, n_cols=n),
                                         SimOptions(spp=spp, bounces=3, noise="default", seed=5))
        return made[key]
    return get


@pytest.fixture(scope="module")
def folds(sessions):
    """Both setups of the paper's object E at 96x96 under 5 lamps, estimated with I, II and III."""
    out = {}
    # the glossy fold's 2 % needs 1.6 M photons per lamp and 32 lamp-angle bins (docs/photon.md: at 400 000 the
    # photon noise alone moves a band by up to 2.7 %; at 16 bins the bins' interpolation error is ~1 % of the
    # indirect light at the fold-facing columns)
    for scene, kw in (("vfold-glossy", {"photons": 1_600_000, "column_bins": 32}), ("vfold", {})):
        s = sessions(scene, 96, FOLD_LAMPS, 64)
        reports = estimate_session(s, ["local", "radiosity", "photon"], config(**kw))
        out[scene] = (s, reports)
    return out


@pytest.fixture(scope="module")
def duck(sessions):
    s = sessions("duck", 96, (42, 41, 10, 11, 48, 49, 59, 58, 0, 1, 4, 7), 16)
    return s, estimate_session(s, ["local", "radiosity", "photon"], config())


@pytest.fixture(scope="module")
def spot(sessions):
    """The real textured mesh under the planner's first 12 lamps at 96x96."""
    s = sessions("spot", 96, (18, 17, 59, 47, 1, 0, 10, 11, 48, 49, 44, 55), 16)
    return s, estimate_session(s, ["local", "radiosity", "photon"], config())


def table3(reports):
    """Mean image error per method, every method rendered by method III's photon map (the paper's Table 3)."""
    return {m: e["mean"] for m, e in reports["photon"].extra["table3"]["methods"].items()}


def fold_bands(session, method):
    """Mean rho_d / truth - 1 over the fold-facing columns (|phi| <= 7.5 deg) in bands of |z - 0.15|, where the
    diffuse state is estimated and no misfit is flagged."""
    res = session.read_results(method)
    truth = session.read_truth()[0]
    n = truth.shape[0]
    z = (np.arange(n) + 0.5) / n * 0.3
    cols = [c % n for c in range(-2, 3)]
    ratio = (res.params["rho_d"] / truth).mean(axis=-1)[:, cols]
    ok = ((diffuse_state(res.flags) == ESTIMATED) & ((res.flags & NOTE_MISFIT) == 0))[:, cols]
    bands = []
    for lo, hi in ((0, 0.02), (0.02, 0.04), (0.04, 0.06), (0.06, 0.08), (0.08, 0.11)):
        sel = ((np.abs(z - 0.15) >= lo) & (np.abs(z - 0.15) < hi))[:, None] & ok
        assert sel.sum() >= 10
        bands.append(ratio[sel].mean() - 1)
    return np.array(bands)


def scanned_fold_session(path, scene):
    """The fold rendered as the surface the scan sees (its grid mesh, one-sided, true reflectance): a fold the
    cylindrical scan covers whole. (The built-in fold's faces pass through the rotation axis; the scan holds 46 %
    of their area at 96x96.)"""
    rig = RigConfig(n_rows=96, n_cols=96)
    base = Renderer(get_scene(scene), rig)
    rng = base.range_image()
    truth = base.truth()
    mesh = range_to_mesh(rng, rig)
    pv = mesh.pixel_vertex.reshape(-1)
    px = np.nonzero(pv >= 0)[0]
    vertex_point = np.full(len(mesh.vertices), -1)
    vertex_point[pv[px]] = np.arange(len(px))
    params = (truth[0].reshape(-1, 3)[px], truth[1].reshape(-1, 3)[px], truth[2].reshape(-1)[px])
    renderer = Renderer(scanned_surface_scene(mesh.vertices, mesh.faces, mesh.normals, params, vertex_point), rig)
    return fold_session(path, rig, "scanned fold", scene, rng, truth, renderer, spp=64)


def fold_session(path, rig, name, scene, range_image, truth, renderer, spp):
    """A session of the fold lamps captured by `renderer`, with the given range scan and truth."""
    s = Session.create(path, rig, name, scene=scene, seed=5)
    s.write_range(range_image.astype(np.float32))
    s.write_truth(*truth)
    s.set_plan(list(FOLD_LAMPS))
    opts = SimOptions(spp=spp, bounces=3, noise="default", seed=5)
    for lamp in FOLD_LAMPS:
        s.write_capture(lamp, simulated_capture(renderer, [lamp], opts, lamp), spp=spp, bounces=3, noise="default")
    return s


def test_glossy_fold_scanned_whole_rho_d_is_flat_with_method_three_where_method_two_is_biased(tmp_path):
    s = scanned_fold_session(tmp_path / "scanned", "vfold-glossy")
    # the photons on the scene's own surface: the grid mesh, not bridged (straight_turn_deg = 0), no gap boost
    estimate_session(s, ["local", "radiosity", "photon"],
                     config(photons=1_600_000, column_bins=32, gap_cap=1.0, straight_turn_deg=0.0))
    iii, ii = fold_bands(s, "photon"), fold_bands(s, "radiosity")
    assert np.abs(iii).max() < 0.02        # every band (Fig. 21); measured -0.1, +0.2, -1.0, -0.3, +0.3 % (the
                                           # scene shaded with the scan's crease-aware normals: with area-weighted
                                           # ones, which the methods do not use, the fold line was +2.6 %)
    assert ii.min() > 0.06                 # method II counts specular interreflection as albedo; measured +7..+14 %


def test_glossy_fold_rho_d_is_flat_with_method_three_where_method_two_is_biased(folds):
    s, _ = folds["vfold-glossy"]
    iii, ii = fold_bands(s, "photon"), fold_bands(s, "radiosity")
    # the built-in fold, whose faces the scan holds only in part: bridged where the scan runs on straight, the
    # gap boost for the rest (docs/photon.md)
    assert np.abs(iii).max() < 0.02        # every band (Fig. 21); measured +0.5, +0.4, -0.2, -1.8, -0.1 %
                                           # (photon seeds 1, 2: max 1.7, 1.2 %)
    assert ii.min() > 0.08                 # Fig. 21's bias of method II; measured +11..+17 %


def test_the_truth_is_a_fixed_point_of_the_joint_solver(folds):
    # started from the true reflectance the solver must stay there. It did not while a point that no usable
    # observation constrains took rho_d = 0: the surface the photons' mesh bridges takes its neighbours' values,
    # and the fold lost a quarter of its indirect light (faces' rho_d +4 % after two iterations)
    s, _ = folds["vfold-glossy"]
    prep, cfg = prepare(s), load_estimation_config()
    truth = s.read_truth()
    p0 = at_points(prep, {"rho_d": truth[0], "rho_s": truth[1], "sigma": truth[2]})
    n = len(p0[2])
    states = (np.full(n, ESTIMATED, np.uint32), np.full(n, ESTIMATED, np.uint32), np.zeros(n, np.uint32))
    res = estimate_photon(prep.obs, prep.images, s.rig.sensor, photon_model(prep, cfg.photon, p0), p0, states,
                          dataclasses.replace(cfg.photon, tolerance=0.0), cfg.local, prep.surface.shape)
    unobserved = ~usable_observations(prep.obs, prep.images, s.rig.sensor, cfg.local.cos_min).any(axis=0)
    assert unobserved.sum() > 100 and np.array_equal(res.rho_d[unobserved], p0[0][unobserved])
    faces = (np.abs(p0[0][:, 0] - p0[0][:, 2]) > 0.1) & ~unobserved   # the coloured faces, not the grey body
    rel = (res.rho_d / p0[0]).mean(axis=1)[faces] - 1
    assert len(res.iterations) > 2
    assert abs(np.median(rel)) < 0.01            # measured +0.5 % (+4 % while they took 0)


def test_diffuse_fold_methods_two_and_three_agree(folds):
    s, _ = folds["vfold"]
    iii, ii = fold_bands(s, "photon"), fold_bands(s, "radiosity")
    assert np.abs(iii - ii).max() < 0.04          # measured 0.9 % (Fig. 20: no difference)
    assert np.abs(iii).max() < 0.05 and fold_bands(s, "local").max() > 0.15


def test_duck_image_error_of_method_three_below_one_and_two(duck):
    _, r = duck
    img = {m: r[m].image_error.mean for m in ("local", "radiosity", "photon")}
    assert img["photon"] < 0.95 * min(img["radiosity"], img["local"])      # measured 10.5 vs 11.7 (II), 12.0 (I)
    common = table3(r)
    assert common["photon"] == pytest.approx(img["photon"])                # III's own renderer is the common one
    assert common["photon"] < 0.95 * common["radiosity"]                    # measured 10.5 vs 12.2
    assert common["radiosity"] < 0.95 * common["local"]                     # measured 12.2 vs 14.4
    s = duck[0]
    truth = s.read_truth()[0]

    def median_rel(method):
        res = s.read_results(method)
        ok = (diffuse_state(res.flags) == ESTIMATED) & np.isfinite(truth).all(-1) & ((res.flags & NOTE_MISFIT) == 0)
        return np.median(np.abs(res.params["rho_d"] - truth).mean(-1)[ok] / truth.mean(-1)[ok])

    # parameter errors against truth (reported for all three): III's median rho_d error is below method I's (1.7
    # vs 1.9 %), II's is lower (1.2 %): docs/photon.md
    assert median_rel("photon") < 0.03 and median_rel("radiosity") < median_rel("local")


def test_duck_rho_d_of_method_three_has_no_tail_of_lobes_that_took_albedo(duck):
    # lobes of 0.4-0.9 rad that absorbed model error (gain ~10 reduced-chi^2 units) took up to 90 % of some points'
    # albedo and, through 5.4's row interpolation, their rows': a lobe must now gain lobe_chi2 x reduced chi^2
    s = duck[0]
    truth = s.read_truth()
    ok = np.isfinite(truth[2]) & (truth[0].mean(-1) > 0.02)
    res = {m: s.read_results(m) for m in ("local", "radiosity", "photon")}
    for r in res.values():
        # the points each method fits whole (not those given a lobe from their neighbours or material)
        ok &= (diffuse_state(r.flags) == ESTIMATED) & ((r.flags & NOTE_LOBE_FROM_NEIGHBOURS) == 0)
    err = np.abs(res["photon"].params["rho_d"] - truth[0]).mean(-1)[ok] / truth[0].mean(-1)[ok]
    assert err.mean() < 0.03                    # measured 2.01 % on the 3554 points all three estimate (was 3.5 %)
    # measured 5 points; was 125 (46 with 5.4's row interpolation; 89 while the lobe fill's window stayed at two
    # rows a side, where it held only three lobes, two of them 0.5 rad wide)
    assert (err > 0.2).sum() < 0.02 * ok.sum()


def test_textured_mesh_image_error_of_method_three_below_one_and_two(spot):
    _, r = spot
    common = table3(r)
    # measured 14.58 vs 15.57 (I), 16.15 (II). Before methods I and II took lobes from their neighbours and
    # materials (issue 22) they scored 22.2 and 21.6 and III 14.56: III is unchanged, I and II came closer
    assert common["photon"] < min(common["local"], common["radiosity"])
    te = {m: {k: r[m].truth_rel(k) for k in ("rho_d", "rho_s", "sigma")} for m in ("local", "radiosity", "photon")}
    assert all(np.isfinite(e[k]) for e in te.values() for k in ("rho_d", "rho_s", "sigma"))
    # method II's edge rule keeps the texture (the paper's patch mean blurs it: 27 % here)
    assert te["radiosity"]["rho_d"] < te["local"]["rho_d"]    # measured 4.7 vs 5.7 %


def test_cli_table_prints_table_three_with_every_method_rendered_by_the_photon_map(duck):
    from app.cli.main import format_reports
    text = format_reports(duck[1])
    assert "Table 3 as the paper" in text
    assert all(f"\n{m} " in text.split("Table 3 as the paper")[1] for m in ("local", "radiosity", "photon"))


def test_joint_solver_error_never_increases_and_converges_within_ten_iterations(duck):
    its = duck[1]["photon"].extra["iterations"]
    chi2 = [it["chi2"] for it in its]
    err = [it["error"] for it in its]
    assert 1 <= len(its) - 1 <= 10
    assert all(b <= a for a, b in zip(chi2, chi2[1:], strict=False))            # its objective, by construction
    assert all(b <= a * 1.005 for a, b in zip(err, err[1:], strict=False))      # eq. 14 unweighted: within 0.5 %
    assert err[-1] < err[0]
    # and its estimate explains the captures far better than its start, method II's, under the same renderer and
    # pixels (Table 3): measured relative RMSE 0.112 vs 0.143. (The error of the start itself, 0.104, now
    # includes the lobe fill's median prior; with 5.4's row interpolation it was 0.125, and 0.175 when that
    # still spread single odd lobes over whole rows; the end is 0.093 either way.)
    # measured 0.116 vs 0.140 for method II (0.147 before II took lobes from its neighbours and materials)
    t3 = duck[1]["photon"].extra["table3"]["methods"]
    assert t3["photon"]["relative_rmse"] < 0.85 * t3["radiosity"]["relative_rmse"]
    assert all(it["elapsed_s"] >= 0 for it in its)


def test_paper_variant_records_its_oscillating_curve(sessions):
    s = sessions("duck", 64, (53, 41, 1, 0, 59, 47), 16)
    r = estimate_session(s, ["photon"], config(variant="paper", photons=100_000))["photon"]
    err = [it["error"] for it in r.extra["iterations"]]
    assert len(err) == 51 and [it["iteration"] for it in r.extra["iterations"]] == list(range(51))
    # its first step (a: rho_d with the specular term ignored) raises eq. 14 from method II's start, the steps after
    # lower it again: 0.1207 -> 0.1291 -> 0.1209 (iteration 42), then it oscillates
    assert err[1] > err[0] and min(err[2:]) < err[1]
    assert any(b > a for a, b in zip(err[2:], err[3:], strict=False))     # the paper's oscillation (Fig. 24)
    assert r.extra["best_iteration"] == int(np.argmin(err))


def test_same_seed_same_result(sessions, tmp_path):
    s = sessions("duck", 64, (53, 41, 1, 0, 59, 47), 16)
    cfg = config(photons=50_000, joint_iterations=2)
    maps = []
    for _ in range(2):
        estimate_session(s, ["photon"], cfg)
        maps.append(s.read_results("photon").params)
    for k in ("rho_d", "rho_s", "sigma"):
        assert np.array_equal(maps[0][k], maps[1][k], equal_nan=True)


def test_photon_alone_renders_its_initial_method_in_table_three(sessions):
    s = sessions("duck", 64, (53, 41, 1, 0, 59, 47), 16)
    r = estimate_session(s, ["photon"], config(photons=20_000, joint_iterations=1))["photon"]
    assert r.extra["initial"] == "radiosity"
    assert list(r.extra["table3"]["methods"]) == ["radiosity", "photon"]
    assert r.extra["table3"]["methods"]["photon"]["mean"] == pytest.approx(r.image_error.mean)


def white_fold_session(path):
    """The paper's fold with albedo 0.95 everywhere (vgroove's faces): interreflection up to half the light.

    (The built-in vgroove's faces are steeper than the cylindrical scan resolves at test sizes, so none of its
    inner points is observed.)"""
    rig = RigConfig(n_rows=64, n_cols=64)
    white = np.array([0.95, 0.95, 0.95])

    def material(prim, bary, points):
        n = len(prim)
        return np.tile(white, (n, 1)), np.zeros((n, 3)), np.full(n, 0.1)

    scene = dataclasses.replace(get_scene("vfold"), material=material)
    renderer = Renderer(scene, rig)
    return fold_session(path, rig, "white-fold", "vfold", renderer.range_image(), renderer.truth(), renderer, spp=16)


def test_bright_fold_stays_finite_bounded_and_flags_what_it_cannot_trust(tmp_path):
    s = white_fold_session(tmp_path / "white")
    r = estimate_session(s, ["photon"], config(photons=200_000, max_indirect_share=0.3))["photon"]
    res = s.read_results("photon")
    surface = np.isfinite(s.read_range())
    for k in ("rho_d", "rho_s", "sigma"):
        assert np.isfinite(res.params[k][surface]).all()
    assert res.params["rho_d"][surface].max() <= 1.0
    assert r.extra["interreflection"]["max_indirect_share"] > 0.3          # the stiff case is exercised
    assert r.extra["interreflection"]["flagged_points"] > 0
    assert ((res.flags[surface] & NOTE_DIVERGED) > 0).any()
    errs = [it["error"] for it in r.extra["iterations"]]
    assert len(errs) >= 2 and errs[-1] < errs[0]                       # no divergence


def test_cli_estimate_photon_paper_variant_writes_results(sessions, capsys):
    s = sessions("duck", 64, (53, 41, 1, 0, 59, 47), 16)
    cfg_file = s.path / "est.toml"
    cfg_file.write_text("[local]\nvariant = \"robust\"\n[photon]\nphotons = 20000\nmax_iterations = 3\n")
    assert main(["estimate", str(s.path), "--methods", "III", "--variant", "paper", "--config", str(cfg_file),
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)["photon"]
    assert out["variant"] == "paper" and len(out["iterations"]) == 4
    assert (s.path / "results" / "photon" / "params.exr").is_file()


def test_photon_config_section_is_validated_by_key(tmp_path):
    path = tmp_path / "est.toml"
    path.write_text("[photon]\nphotons = 10\n")
    with pytest.raises(PhotonConfigError, match="photon.photons"):
        load_estimation_config(path)
    with pytest.raises(PhotonConfigError, match="unknown key photon.bogus"):
        photon_config_from_dict({"bogus": 1})
    with pytest.raises(PhotonConfigError, match="photon.variant"):
        photon_config_from_dict({"variant": "robust"})
    with pytest.raises(PhotonConfigError, match="photon.straight_turn_deg"):
        photon_config_from_dict({"straight_turn_deg": 90.0})
    with pytest.raises(PhotonConfigError, match="photon.straight_jump"):
        photon_config_from_dict({"straight_jump": 0.0})
    assert load_estimation_config().photon == dataclasses.replace(PhotonConfig())
