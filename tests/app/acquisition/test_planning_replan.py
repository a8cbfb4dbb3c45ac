"""An operator's own lamp list gets the planner's coverage (from the classes the plan was made with)."""

from __future__ import annotations

import pytest

from app.acquisition.planning import load_planner_config, plan_range, replan, scene_range
from app.configs import rig_for


@pytest.fixture(scope="module")
def outcome():
    rig = rig_for(None, 32, 32)
    return plan_range(scene_range("duck", rig), rig, load_planner_config())


def test_replanning_the_planner_s_own_lamps_gives_its_table1_row(outcome):
    again = replan(outcome, outcome.report["selected"], load_planner_config())
    assert again.report["table1"] == outcome.report["table1"]
    assert again.report["curve"]["diffuse"] == outcome.report["curve"]["diffuse"]


def test_dropping_a_lamp_never_raises_coverage_and_adding_never_lowers_it(outcome):
    cfg, lamps = load_planner_config(), outcome.report["selected"]
    fewer = replan(outcome, lamps[:-3], cfg).report
    more = replan(outcome, [*lamps, *[p for p in range(60) if p not in lamps][:5]], cfg).report
    base = outcome.report
    for key in ("diffuse_coverage", "specular_coverage"):
        assert fewer[key] <= base[key] <= more[key]
    assert fewer["edited"] and fewer["n_selected"] == len(lamps) - 3


def test_a_lamp_that_is_not_a_candidate_is_refused(outcome):
    with pytest.raises(ValueError, match="not among the candidate lamps"):
        replan(outcome, [0, 99], load_planner_config())
