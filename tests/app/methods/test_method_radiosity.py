"""Method II (inverse radiosity) on simulated sessions: the fold, gloss, the stiff groove, convexity, the cache."""

import json
import shutil

import numpy as np
import pytest

from app.acquisition.simulate import SimOptions, simulate_session
from app.cli.main import main
from app.methods.pipeline import EstimationConfig, estimate_session, load_estimation_config
from app.methods.prepared import at_points, prepare
from app.session.store import Session
from estimation.core.metrics import image_error
from estimation.core.rerender import render_direct
from estimation.core.rig import RigConfig
from estimation.core.states import ESTIMATED, NOTE_DIVERGED, diffuse_state
from estimation.local import LocalConfig
from estimation.radiosity.solve import RadiosityConfig, RadiosityConfigError

RIG = RigConfig(n_rows=96, n_cols=96)
FOLD_LAMPS = (17, 29, 41, 5, 53)          # the centre column of the lamp grid, bottom to top
CFG = EstimationConfig(local=LocalConfig(variant="robust"), radiosity=RadiosityConfig(rays_per_patch=256))
FAST = EstimationConfig(local=LocalConfig(variant="robust"), radiosity=RadiosityConfig())


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tmp_path_factory.mktemp("radiosity")


@pytest.fixture(scope="module")
def vfold(root):
    """Setup 1: the diffuse fold with little Monte Carlo noise (the estimate is compared pixel by pixel)."""
    s = simulate_session(root / "vfold", "vfold", FOLD_LAMPS, RIG, SimOptions(spp=256, bounces=4, noise="none",
                                                                                 seed=5))
    return s, estimate_session(s, ["local", "radiosity"], CFG, savings=False)


@pytest.fixture(scope="module")
def glossy(root):
    s = simulate_session(root / "glossy", "vfold-glossy", FOLD_LAMPS, RIG, SimOptions(spp=64, bounces=4,
                                                                                         noise="none", seed=5))
    return s, estimate_session(s, ["local", "radiosity"], FAST, savings=False)


@pytest.fixture(scope="module")
def groove(root):
    """The stiff case: a deep, narrow, near-white groove, with sensor noise (192 rows mesh its faces)."""
    rig = RigConfig(n_rows=192, n_cols=64)
    s = simulate_session(root / "groove", "vgroove", (17, 29, 41), rig, SimOptions(spp=32, bounces=8,
                                                                                   noise="default", seed=3))
    return s, rig, estimate_session(s, ["radiosity"], FAST, savings=False)["radiosity"]


def column_zero_error(session, method: str, rig: RigConfig = RIG) -> tuple[np.ndarray, np.ndarray]:
    """Relative rho_d error (RGB mean) along column 0 at estimated face pixels, and their heights z."""
    res = session.read_results(method)
    truth = session.read_truth()[0]
    z = rig.z_min + (np.arange(rig.n_rows) + 0.5) * (rig.z_max - rig.z_min) / rig.n_rows
    pitch = (rig.z_max - rig.z_min) / rig.n_rows
    # the faces: not within two rows of the crease, where the scan's normal averages both faces
    face = np.isfinite(truth[:, 0, 0]) & (np.abs(z - 0.15) > 2 * pitch)
    ok = face & (diffuse_state(res.flags)[:, 0] == ESTIMATED)
    return (res.params["rho_d"][ok, 0] / truth[ok, 0]).mean(axis=-1) - 1, z[ok]


def test_vfold_profile_is_flat_within_2_percent_where_method_one_is_many_times_off(vfold):
    session, _ = vfold
    err2, z2 = column_zero_error(session, "radiosity")
    err1, _ = column_zero_error(session, "local")
    assert len(err2) >= 60                       # the faces are estimated over (nearly) all their rows
    assert np.abs(err2).max() < 0.02             # Fig. 16: flat across the fold
    assert err1.max() > 0.25                     # method I counts the interreflected light as albedo
    assert err1.max() > 10 * np.abs(err2).max()


def test_vfold_report_accounts_for_form_factors_and_the_forward_solve(vfold):
    _, reports = vfold
    r = reports["radiosity"]
    ff = r.extra["form_factors"]
    assert ff["rays"] == ff["rays_per_patch"] * ff["patches"] > 0 and ff["seconds"] > 0 and not ff["cached"]
    assert 0 < ff["mass"] < 1 and ff["max_row_sum"] <= 1
    assert r.wall_s["form_factors"] > 0 and r.wall_s["interreflection"] > 0
    sol = r.extra["solver"]
    assert sol["converged"] and len(sol["iterations"]) == len(FOLD_LAMPS)
    assert sol["max_residual"] < 10 * sol["tol"] and sol["max_iterations"] >= 2
    assert not r.extra["interreflection_skipped"] and r.extra["per_column"] == "model"


def test_rerendering_with_diffuse_interreflection_matches_the_captures_better_than_direct_light(vfold):
    session, reports = vfold
    prep = prepare(session)
    maps = session.read_results("radiosity").params
    captured = prep.images / session.rig.sensor.gain
    usable = np.isfinite(prep.images).all(-1)
    direct = image_error(captured, render_direct(prep.obs, *at_points(prep, maps)), usable)["relative_rmse"]
    assert reports["radiosity"].image_error.relative_rmse < 0.8 * direct


def test_form_factors_are_cached_and_reused_on_re_estimation(groove, tmp_path):
    original, _, first = groove
    ff = first.extra["form_factors"]
    assert (original.path / ff["file"]).is_file() and not ff["cached"]
    shutil.copytree(original.path, tmp_path / "copy")
    session = Session.open(tmp_path / "copy")
    again = estimate_session(session, ["radiosity"], FAST, savings=False)["radiosity"]
    assert again.extra["form_factors"]["cached"] and again.extra["form_factors"]["rays"] == 0
    assert again.truth_error == first.truth_error
    other = EstimationConfig(local=FAST.local, radiosity=RadiosityConfig(rays_per_patch=16))
    changed = estimate_session(session, ["radiosity"], other, savings=False)["radiosity"]
    assert not changed.extra["form_factors"]["cached"]


def test_a_corrupt_form_factor_cache_is_recomputed(groove, tmp_path):
    original, _, first = groove
    shutil.copytree(original.path, tmp_path / "copy")
    session = Session.open(tmp_path / "copy")
    (session.path / first.extra["form_factors"]["file"]).write_bytes(b"not a zip file")
    again = estimate_session(session, ["radiosity"], FAST, savings=False)["radiosity"]
    assert not again.extra["form_factors"]["cached"] and again.truth_error == first.truth_error


def test_vfold_glossy_is_still_overestimated_near_the_fold(glossy):
    """Setup 2 (Fig. 17): light the opposite face reflects specularly is not in the radiosity model."""
    session, reports = glossy
    err2, z = column_zero_error(session, "radiosity")
    err1, z1 = column_zero_error(session, "local")
    near, far = np.abs(z - 0.15) < 0.03, (np.abs(z - 0.15) > 0.08) & (np.abs(z - 0.15) < 0.11)
    bias_near, bias_far = err2[near].mean(), err2[far].mean()
    assert near.sum() >= 5 and far.sum() >= 5
    assert bias_near > 0.10                      # measured: about +0.19 with these captures
    assert bias_near > bias_far                  # growing towards the fold
    assert bias_near < err1[np.abs(z1 - 0.15) < 0.03].mean()    # but the diffuse part is removed
    assert "specular interreflection" in reports["radiosity"].extra["not_modelled"]


def test_stiff_white_groove_stays_finite_reports_the_solve_and_flags_what_it_cannot_trust(groove):
    s, rig, r = groove
    res = s.read_results("radiosity")
    surface = np.isfinite(s.read_range())
    for name in ("rho_d", "rho_s", "sigma"):
        assert np.isfinite(res.params[name][surface]).all()
    assert r.extra["interreflection"]["indirect_to_direct"]["median"] > 1.0     # interreflection dominates
    sol = r.extra["solver"]
    assert all(k > 0 for k in sol["iterations"]) and np.isfinite(sol["max_residual"])
    flagged = (res.flags & NOTE_DIVERGED) > 0
    assert sol["untrusted_points"] > 0 and flagged.sum() == sol["untrusted_points"]
    assert sol["albedo_clipped_patches"] > 0     # noise pushes some albedos above 1: clipped for the solve
    err, _ = column_zero_error(s, "radiosity", rig)
    assert len(err) > 20 and abs(np.median(err)) < 0.05


def test_convex_scene_skips_interreflection_and_equals_method_one(root):
    s = simulate_session(root / "sphere", "sphere", (17, 29, 41, 5, 53), RIG, SimOptions(spp=1, bounces=0,
                                                                                         noise="default", seed=1))
    reports = estimate_session(s, ["local", "radiosity"], CFG, savings=False)
    r = reports["radiosity"]
    assert r.extra["interreflection_skipped"] and r.extra["form_factors"]["rays"] == 0
    assert any(e.stage == "interreflection" and "convex" in e.why for e in r.skipped)
    one, two = s.read_results("local"), s.read_results("radiosity")
    for name in ("rho_d", "rho_s", "sigma"):
        assert np.array_equal(one.params[name], two.params[name], equal_nan=True)
    assert np.array_equal(one.flags, two.flags)


def test_cli_estimate_with_methods_radiosity_writes_its_results(groove, capsys):
    session, _, _ = groove
    assert main(["estimate", str(session.path), "--methods", "II", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["radiosity"]["method"] == "radiosity" and "form_factors" in out["radiosity"]
    assert "radiosity" in session.results_methods()


def test_default_config_file_equals_the_radiosity_defaults():
    assert load_estimation_config().radiosity == RadiosityConfig()


def test_bad_radiosity_config_value_names_the_key(tmp_path):
    path = tmp_path / "est.toml"
    path.write_text("[radiosity]\nalbedo_rule = \"pixel\"\n")
    with pytest.raises(RadiosityConfigError, match="radiosity.albedo_rule"):
        load_estimation_config(path)
