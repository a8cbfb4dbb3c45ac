"""The 2.3.2 greedy lamp selection, its report and its configuration."""

import dataclasses
import itertools
import tomllib
from pathlib import Path

import numpy as np
import pytest

from estimation.core.noise import noise_sd
from estimation.core.observe import NOT_VISIBLE, T_BOTH, T_DIFF, T_NONE, observation_geometry
from estimation.core.rig import ConfigError, RigConfig
from estimation.core.surface import range_to_mesh
from estimation.planning.classify import ModelClassConfig, model_classes, negligible_specular, specular_bound
from estimation.planning.planner import (
    DIFFUSE,
    SPECULAR,
    PlannerConfig,
    coverage_of,
    estimable_counts,
    format_table1_row,
    greedy_select,
    no_diffuse_facing,
    planner_config_from_dict,
    selection_of,
    specular_threshold,
    table1_row,
)
from sim.render import Renderer
from sim.scenes import get_scene

CONFIG = Path(__file__).resolve().parents[3] / "configs" / "estimation.toml"
FREE = PlannerConfig(stop_fraction=0.0)      # th = 1: the rule runs until no lamp adds a point


def random_classes(seed: int, n_lamps: int = 7, n_points: int = 40) -> np.ndarray:
    """A small random class array [P, N]."""
    rng = np.random.default_rng(seed)
    return rng.choice([NOT_VISIBLE, T_NONE, T_DIFF, T_BOTH], size=(n_lamps, n_points), p=[0.3, 0.3, 0.15, 0.25])


def counts_with(cls: np.ndarray, rows: list[int], cfg: PlannerConfig) -> tuple[int, int]:
    """Brute force: diffuse- and specular-estimable points with exactly these rows."""
    chosen = np.zeros(len(cls), bool)
    chosen[rows] = True
    return estimable_counts(cls, chosen, cfg.min_diffuse, cfg.min_specular)


# ---------------------------------------------------------------- the greedy rule


@pytest.mark.parametrize("seed", range(6))
def test_each_pick_has_the_largest_marginal_gain_of_its_kind(seed):
    cls = random_classes(seed)
    sel = greedy_select(cls, FREE)
    rows: list[int] = []
    for row, kind in zip(sel.rows.tolist(), sel.kinds, strict=True):
        base = counts_with(cls, rows, FREE)
        k = 0 if kind == DIFFUSE else 1
        gains = {p: counts_with(cls, rows + [p], FREE)[k] - base[k] for p in range(len(cls)) if p not in rows}
        if kind == SPECULAR and max(gains.values()) < sel.threshold:
            # look-ahead pick: a member of the best pair
            pairs = {(p, q): counts_with(cls, rows + [p, q], FREE)[1] - base[1]
                     for p, q in itertools.combinations(gains, 2)}
            best = max(pairs.values())
            assert any(row in pq for pq, g in pairs.items() if g == best)
        else:
            assert gains[row] == max(gains.values())
        rows.append(row)


def test_picks_alternate_between_diffuse_and_specular():
    cls = random_classes(3, n_lamps=10, n_points=200)
    sel = greedy_select(cls, FREE)
    assert sel.kinds[:4] == (DIFFUSE, SPECULAR, DIFFUSE, SPECULAR)


def test_first_specular_pick_looks_ahead_to_the_best_pair():
    # no T_diff anywhere; lamps 1 and 2 together see points 0..5 as T_both, lamp 0 pairs with nobody.
    cls = np.full((4, 8), T_NONE)
    cls[1, :6] = cls[2, :6] = T_BOTH
    cls[0, 6] = cls[3, 7] = T_BOTH
    sel = greedy_select(cls, FREE)
    assert set(sel.rows[:2].tolist()) == {1, 2}
    assert sel.specular.tolist()[:3] == [0, 0, 6]


def test_a_point_lit_by_no_candidate_lamp_is_never_covered():
    cls = random_classes(1)
    cls[:, 0] = NOT_VISIBLE
    sel = greedy_select(cls, FREE)
    cov = coverage_of(cls, np.arange(len(cls)), FREE)
    assert cov["diffuse_coverage_all60"] <= (cls.shape[1] - 1) / cls.shape[1]
    chosen = np.zeros(len(cls), bool)
    chosen[sel.rows] = True
    n_diff = (cls[chosen] == T_DIFF).sum(axis=0)
    n_both = (cls[chosen] == T_BOTH).sum(axis=0)
    assert n_diff[0] == 0 and n_both[0] == 0
    assert sel.diffuse[-1] == (n_diff >= 1).sum() and sel.specular[-1] == (n_both >= 2).sum()


def test_pixels_without_geometry_count_against_coverage():
    cls = np.full((2, 4), T_DIFF)
    sel = greedy_select(cls, FREE, n_points=8)
    assert table1_row(sel)["diffuse_coverage"] == pytest.approx(0.5, abs=1e-12)


def test_selection_stops_when_the_best_specular_gain_is_below_th():
    # 100 points become specular-estimable with lamps 0+1; lamp 2 would add 9 more (with lamp 0); th = 10.
    cls = np.full((3, 120), T_NONE)
    cls[0, :109] = T_BOTH
    cls[1, :100] = T_BOTH
    cls[2, 100:109] = T_BOTH
    cfg = PlannerConfig(stop_fraction=0.0917)      # S_all = 109 -> th = ceil(9.9953) = 10
    sel = greedy_select(cls, cfg)
    assert sel.specular_all == 109 and sel.threshold == 10
    assert sorted(sel.rows.tolist()) == [0, 1]
    assert greedy_select(cls, dataclasses.replace(cfg, stop_fraction=0.08)).rows.tolist()[-1] == 2   # th = 9


def test_threshold_is_the_configured_fraction_of_all_lamp_specular_points():
    assert specular_threshold(14436, 0.01) == 145
    assert specular_threshold(1000, 0.01) == 10
    assert specular_threshold(0, 0.01) == 1


def test_diffuse_picks_continue_to_the_reachable_maximum():
    cls = np.full((5, 50), T_NONE)
    cls[0, :40] = T_DIFF
    cls[3, 40:49] = T_DIFF
    cls[4, 49] = T_DIFF                         # the last point needs its own lamp
    sel = greedy_select(cls, FREE)
    row = table1_row(sel)
    assert row["diffuse_coverage"] == row["diffuse_coverage_all60"] == pytest.approx(1.0, abs=1e-12)
    assert row["lamps_for_full_diffuse"] == 3
    assert format_table1_row(row) == "3(3)  100.0%  0.00%  0.00%"


def test_max_lamps_caps_the_selection():
    sel = greedy_select(random_classes(2, n_lamps=10, n_points=300), dataclasses.replace(FREE, max_lamps=3))
    assert len(sel.rows) == 3


def test_selection_of_a_given_order_counts_coverage_after_each_lamp():
    cls = random_classes(4)
    sel = selection_of(cls, np.array([3, 0, 5]), FREE)
    for k in range(4):
        assert (sel.diffuse[k], sel.specular[k]) == counts_with(cls, [3, 0, 5][:k], FREE)


# ---------------------------------------------------------------- on a real scene


@pytest.fixture(scope="module")
def sphere_obs():
    rig = RigConfig(n_rows=64, n_cols=64)
    obs = observation_geometry(range_to_mesh(Renderer(get_scene("sphere"), rig).range_image(), rig), rig)
    return rig, obs


def test_sphere_plan_reaches_the_all_lamp_specular_coverage(sphere_obs):
    _, obs = sphere_obs
    row = table1_row(greedy_select(obs.cls, PlannerConfig()))
    assert row["n_selected"] <= 20
    assert row["specular_coverage"] >= 0.95 * row["specular_coverage_all60"]
    assert row["diffuse_coverage"] == row["diffuse_coverage_all60"]


def test_points_facing_the_camera_have_no_diffuse_only_observation_at_60_degrees(sphere_obs):
    _, obs = sphere_obs
    f = no_diffuse_facing(obs.cls, obs.cos_v, 30.0)
    assert f["facing_points"] > 0.2 * obs.cls.shape[1]
    assert f["fraction"] == pytest.approx(1.0, abs=1e-12)


def test_model_classification_finds_diffuse_only_observations_facing_the_camera(sphere_obs):
    rig, obs = sphere_obs
    cls = model_classes(obs, rig, ModelClassConfig(sigma_max=0.15, rho_s_max=0.6))
    f = no_diffuse_facing(cls, obs.cos_v, 30.0)
    assert f["fraction"] < 0.4        # 100% at 60 degrees; the rest see every lamp within ~2 sigma_max of H
    # never diffuse-only where eq. 2 fails, and T_both only where the paper's eq. 4 holds
    assert not ((cls == T_DIFF) & ~obs.visible).any()
    assert ((cls == T_BOTH) <= (obs.cls == T_BOTH)).all()


def test_model_classification_with_a_loose_sigma_bound_is_stricter_than_60_degrees(sphere_obs):
    rig, obs = sphere_obs
    loose = model_classes(obs, rig, ModelClassConfig(sigma_max=0.6, rho_s_max=1.0))
    assert (loose == T_DIFF).sum() < (obs.cls == T_DIFF).sum()


def test_negligible_specular_compares_the_bounded_lobe_with_the_noise(sphere_obs):
    rig, obs = sphere_obs
    cfg = ModelClassConfig()
    spec = rig.sensor.gain * specular_bound(obs.irradiance[0, :3], obs.theta_r[0, :3], obs.cos_v[:3],
                                            cfg.rho_s_max, cfg.sigma_max)
    diff = rig.sensor.gain * obs.irradiance[0, :3] * cfg.rho_d / np.pi * np.maximum(obs.cos_d[0, :3], 0)
    expect = spec < cfg.noise_k * noise_sd(diff, rig.sensor)
    np.testing.assert_array_equal(negligible_specular(obs, rig.sensor, cfg)[0, :3], expect)


def test_noise_sd_adds_shot_read_and_quantisation_variance():
    rig = RigConfig()
    s = rig.sensor
    q = s.saturation / (2**s.bits - 1)
    assert noise_sd(np.array(2.0), s) == pytest.approx(np.sqrt(2 * s.saturation / s.full_well + s.read_noise**2
                                                               + q * q / 12), rel=1e-12)


# ---------------------------------------------------------------- configuration


def test_shipped_config_loads_with_the_paper_defaults():
    cfg = planner_config_from_dict(tomllib.loads(CONFIG.read_text()))
    assert cfg == PlannerConfig()


def test_config_loader_ignores_other_sections():
    cfg = planner_config_from_dict({"local": {"anything": 1}, "planner": {"stop_fraction": 0.02}})
    assert cfg.stop_fraction == 0.02


@pytest.mark.parametrize(("data", "key"), [
    ({"planner": {"stop_fraction": -0.1}}, "planner.stop_fraction"),
    ({"planner": {"method": "magic"}}, "planner.method"),
    ({"planner": {"max_lamps": 2.5}}, "planner.max_lamps"),
    ({"planner": {"bogus": 1}}, "planner.bogus"),
    ({"planner": {"model": {"sigma_max": 0}}}, "planner.model.sigma_max"),
    ({"planner": {"uncertainty": {"max_lamps": True}}}, "planner.uncertainty.max_lamps"),
])
def test_config_errors_are_one_line_and_name_the_key(data, key):
    with pytest.raises(ConfigError) as e:
        planner_config_from_dict(data)
    assert key in str(e.value) and "\n" not in str(e.value)
