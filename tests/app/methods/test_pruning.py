"""Leaving out what a scene does not need: the pruned run equals the full run within noise, and says what it saved."""

import numpy as np
import pytest

from app.acquisition.simulate import SimOptions, simulate_session
from app.methods.pipeline import METHODS, estimate_session, load_estimation_config, with_variant
from app.session.store import Session
from estimation.core.rig import RigConfig
from estimation.core.states import NOTE_CLIPPED_EXCLUDED, NOTE_ILL_CONDITIONED

RIG = RigConfig(n_rows=64, n_cols=64)
LAMPS = [5, 17, 29, 41, 53, 18, 30, 26, 33, 2, 9, 57]


@pytest.fixture(scope="module")
def session_of(tmp_path_factory):
    root = tmp_path_factory.mktemp("pruning")
    made = {}

    def get(scene):
        if scene not in made:
            made[scene] = simulate_session(root / scene, scene, LAMPS, RIG,
                                           SimOptions(spp=1, bounces=0, noise="default", seed=3)).path
        return made[scene]
    return get


def run(path, variant, prune, methods=tuple(METHODS)):
    session = Session.open(path)
    reports = estimate_session(session, list(methods), with_variant(load_estimation_config(), variant), prune=prune)
    return reports, {m: session.read_results(m) for m in methods}


@pytest.mark.parametrize("scene", ["sphere", "vase"])
@pytest.mark.parametrize("variant", ["paper", "robust"])
def test_pruned_method_one_equals_its_full_run_exactly(session_of, scene, variant):
    _, full = run(session_of(scene), variant, prune=False, methods=("local",))
    reports, pruned = run(session_of(scene), variant, prune=True, methods=("local",))
    for k in ("rho_d", "rho_s", "sigma"):
        np.testing.assert_array_equal(pruned["local"].params[k], full["local"].params[k], err_msg=k)
    np.testing.assert_array_equal(pruned["local"].flags, full["local"].flags)
    assert [e.stage for e in reports["local"].skipped] == ["shadow rays"]


@pytest.mark.parametrize("scene", ["sphere", "vase"])
@pytest.mark.parametrize("variant", ["paper", "robust"])
def test_pruned_run_of_every_method_equals_full_run_within_noise(session_of, scene, variant):
    full_reports, full = run(session_of(scene), variant, prune=False)
    pruned_reports, pruned = run(session_of(scene), variant, prune=True)
    surface = np.isfinite(Session.open(session_of(scene)).read_range())
    for m in METHODS:
        a, b = full[m], pruned[m]
        assert full_reports[m].pruned is False and pruned_reports[m].pruned is True
        for k in ("rho_d", "rho_s", "sigma"):
            np.testing.assert_allclose(b.params[k][surface], a.params[k][surface], atol=1e-6, err_msg=f"{m} {k}")
        assert np.array_equal(a.flags & 0xFFF, b.flags & 0xFFF), m                 # every state
        notes = (a.flags ^ b.flags) >> 16 << 16
        assert not (notes & ~np.uint32(NOTE_ILL_CONDITIONED)).any(), m            # only that note may differ
    skipped = {e.stage: e for e in pruned_reports["local"].skipped}
    assert "shadow rays" in skipped and skipped["shadow rays"].saved_s >= 0
    assert skipped["shadow rays"].saved_how.startswith("measured")        # the full run just before measured it
    for m in METHODS:
        assert pruned_reports[m].full_path.method_s == full_reports[m].wall_s["method_total"]
    assert all(e.why and e.saved_how is not None for e in skipped.values())
    assert pruned_reports["local"].shadow_rays == 0 and full_reports["local"].shadow_rays > 0
    assert not full_reports["local"].skipped


def test_a_lamp_without_coverage_is_dropped_and_changes_nothing(session_of, tmp_path):
    src = Session.open(session_of("sphere"))
    dst = Session.create(tmp_path / "s", src.rig, "sphere")
    dst.write_range(src.read_range())
    dst.write_truth(*src.read_truth())
    for p in LAMPS[:6]:
        dst.write_capture(p, src.read_capture(p))
    dst.write_capture(LAMPS[6], np.full_like(src.read_capture(LAMPS[6]), src.rig.sensor.saturation))  # all clipped
    dst.set_plan(LAMPS[:7])
    cfg = load_estimation_config()
    full = estimate_session(dst, ["local"], cfg, prune=False)["local"]
    a = dst.read_results("local")
    pruned = estimate_session(dst, ["local"], cfg)["local"]
    b = dst.read_results("local")
    assert pruned.dropped_lamps == (LAMPS[6],) and LAMPS[6] not in pruned.lamps and LAMPS[6] in full.lamps
    assert any(e.stage == f"lamps {LAMPS[6]}" and e.saved_s >= 0 for e in pruned.skipped)
    for k in ("rho_d", "rho_s", "sigma"):
        np.testing.assert_array_equal(a.params[k], b.params[k])
    # the one difference: the full run notes the clipped observations it left out, the pruned run never saw them
    np.testing.assert_array_equal(a.flags & ~np.uint32(NOTE_CLIPPED_EXCLUDED), b.flags)


def test_prepared_interreflection_is_decided_once_and_cached(session_of, tmp_path):
    from app.methods.prepared import prepare

    convex = prepare(Session.open(session_of("sphere")))
    assert convex.analysis.interreflection is None                # not asked yet: no ray cast
    assert convex.interreflection() == (False, None)              # one locally convex piece: decided without rays
    fold = simulate_session(tmp_path / "vfold", "vfold", [29, 41], RigConfig(n_rows=32, n_cols=32),
                            SimOptions(spp=1, bounces=0))
    prep = prepare(fold)
    inter, share = prep.interreflection()
    assert inter and share.max() > 0 and prep.analysis.hemisphere_rays == 16 * len(prep.obs.points)
    assert prep.interreflection()[1] is share                      # cached
