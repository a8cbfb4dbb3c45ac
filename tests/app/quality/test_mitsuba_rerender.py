"""`refscan report --mitsuba`: held-out lamps re-rendered by Mitsuba 3 from the estimates on the range-derived mesh
(app/quality/mitsuba_rerender.py). Small sessions, one held-out lamp, few paths; the tests that need Mitsuba are
skipped, saying why, where the extra is not installed; the missing-extra error is tested everywhere."""

from __future__ import annotations

import importlib.util
import json
import math

import numpy as np
import pytest

from app.acquisition.simulate import SimOptions, simulate_session
from app.cli.main import main
from app.methods.forward import prepared_for
from app.methods.pipeline import estimate_session, load_estimation_config
from app.methods.prepared import at_points, captured_radiance
from app.quality.mitsuba_rerender import RerenderSettings, render_lamps, require_mitsuba
from estimation.core.rerender import render_direct
from estimation.core.rig import RigConfig
from sim.mitsuba import runtime
from sim.mitsuba.runtime import MitsubaUnavailable

HELD_OUT = 28


def _mitsuba():
    try:
        return require_mitsuba(RerenderSettings()), ""
    except MitsubaUnavailable as e:
        return None, str(e)


MI, WHY = _mitsuba()
needs_mitsuba = pytest.mark.skipif(MI is None, reason=f"Mitsuba extra not usable here: {WHY}")


@pytest.fixture(scope="module")
def duck(tmp_path_factory):
    """A 32x32 duck (1 bounce, 4 spp, no sensor noise), lamp 28 held out, estimated with method I."""
    s = simulate_session(tmp_path_factory.mktemp("mrerender") / "duck", "duck", [5, 17, 29, 41, 53, 18, 30],
                         RigConfig(n_rows=32, n_cols=32), SimOptions(spp=4, bounces=1, noise="none", seed=2),
                         held_out=[HELD_OUT])
    estimate_session(s, ["local"], load_estimation_config(), savings=False)
    return s


@pytest.fixture(scope="module")
def sphere(tmp_path_factory):
    """A 32x32 sphere (convex: no interreflection, so its capture is exact at any spp), lamp 28 captured."""
    return simulate_session(tmp_path_factory.mktemp("mrerender") / "sphere", "sphere", [HELD_OUT],
                            RigConfig(n_rows=32, n_cols=32), SimOptions(spp=4, bounces=1, noise="none", seed=2))


@needs_mitsuba
def test_report_mitsuba_writes_the_table_with_a_finite_score_for_method_i(duck, tmp_path, capsys):
    out = tmp_path / "report"
    assert main(["report", str(duck.path), "--mitsuba", "--mitsuba-spp", "4", "--out", str(out)]) == 0
    md = (out / "report.md").read_text()
    assert "## Held-out lamps re-rendered by Mitsuba (independent forward model)" in md
    held = json.loads((out / "summary.json").read_text())["held_out_mitsuba"]
    assert set(held) == {"local", "truth.exr"}
    for row in held.values():
        assert row["lamps"] == [HELD_OUT] and row["max_depth"] == [3]     # the capture's 1 bounce + 2
        assert row["n"] > 0 and math.isfinite(row["relative_rmse"]) and math.isfinite(row["psnr"])
    assert "re-rendered by Mitsuba: local relative RMSE" in capsys.readouterr().out


@needs_mitsuba
def test_truth_rerendered_by_mitsuba_matches_the_simulated_capture(sphere):
    rd, rs, sg = sphere.read_truth()
    stats = render_lamps(MI, sphere, {"rho_d": rd, "rho_s": rs, "sigma": sg}, [HELD_OUT], RerenderSettings(spp=4))
    prep = prepared_for(sphere, [HELD_OUT])
    captured, usable = captured_radiance(prep)
    px = prep.obs.pixels
    ok = usable[0] & stats.hit.reshape(-1)[px] & (captured[0].sum(-1) > 0)
    c, m = captured[0][ok], stats.mean[0].reshape(-1, 3)[px][ok]
    rel = np.abs(m - c).sum(-1) / c.sum(-1)
    # Measured at 32x32 (docs/report.md): all 512 usable pixels scored, median 0.15 %, relative RMSE 1.43 %; what
    # is left is the range mesh's normals against the sphere's own, largest at the terminator and the silhouette.
    # No Monte Carlo noise: on a convex object no path sees the surface twice.
    assert ok.sum() == usable[0].sum()
    assert np.median(rel) < 0.003
    assert np.sqrt(np.sum((m - c) ** 2) / np.sum(c**2)) < 0.02
    assert float(stats.variance.max()) == 0.0


@needs_mitsuba
def test_direct_light_rerendered_by_mitsuba_is_refscans_eq1_on_the_same_mesh_at_every_lit_pixel(duck):
    rd, rs, sg = duck.read_truth()
    maps = {"rho_d": rd, "rho_s": rs, "sigma": sg}
    stats = render_lamps(MI, duck, maps, [HELD_OUT], RerenderSettings(spp=1, bounces=0))
    prep = prepared_for(duck, [HELD_OUT])
    px = prep.obs.pixels
    ref = render_direct(prep.obs, *at_points(prep, maps))[0]
    # lit, at angles the methods use (cos_d, cos_v >= [local] cos_min): at grazing light beside a depth edge
    # Mitsuba also tests the light against the triangle's geometric side, which the crease-aware normal can be
    # tilted from (2 pixels of 462 at cos_d 0.035 and 0.001), where eq. 1 follows the shading normal alone
    cos_min = load_estimation_config().local.cos_min
    lit = (ref.sum(-1) > 0) & (prep.obs.cos_d[0] >= cos_min) & (prep.obs.cos_v >= cos_min)
    seen = stats.hit.reshape(-1)[px] & lit
    got = stats.mean[0].reshape(-1, 3)[px]
    rel = np.abs(got - ref).sum(-1)[seen] / ref.sum(-1)[seen]
    # Measured (32x32 duck, lamp 28): 458 of 462 lit pixels seen, median 4.8e-6, worst 0.08 %. With
    # one fixed nudge 50 lit pixels were black (their ray met the back of a fold of the mesh first).
    assert seen.sum() >= 0.98 * lit.sum()
    assert np.median(rel) < 1e-4 and rel.max() < 0.01


@pytest.fixture
def no_mitsuba(monkeypatch):
    """Pretend the mitsuba package is not installed."""
    real = importlib.util.find_spec
    monkeypatch.setattr(runtime.importlib.util, "find_spec",
                        lambda name, *a: None if name in ("mitsuba", "drjit") else real(name, *a))


def test_report_mitsuba_without_the_extra_is_one_line_exit_2_and_writes_nothing(sphere, no_mitsuba, tmp_path,
                                                                                capsys):
    out = tmp_path / "report"
    assert main(["report", str(sphere.path), "--mitsuba", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and 'pip install "refscan[mitsuba]"' in err
    assert not out.exists()


def test_report_mitsuba_spp_below_1_is_one_line_exit_2(sphere, tmp_path, capsys):
    assert main(["report", str(sphere.path), "--mitsuba", "--mitsuba-spp", "0", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--mitsuba-spp 0 is invalid" in err
