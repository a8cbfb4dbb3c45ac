"""The stress suite as tests: every stiff and extreme case passes with every registered method."""

import json

import pytest

from app.cli.main import main
from app.methods.pipeline import METHODS, load_estimation_config
from app.quality.stress import ALL_METHODS, cases, run_case

CASES = {c.name: c for c in cases()}


@pytest.mark.parametrize("name", list(CASES))
def test_stress_case_passes(name, tmp_path):
    r = run_case(CASES[name], tmp_path, load_estimation_config())
    assert r.passed, r.line()
    assert not r.problems
    for m in ALL_METHODS:
        if m not in METHODS:
            assert f"{m}: not registered yet, skipped" in r.notes


def test_stress_cli_prints_json_and_exits_zero_when_the_cases_pass(capsys):
    assert main(["stress", "--json", "--case", "a single captured lamp", "--case", "rho_s = 0"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["passed"] and [c["name"] for c in doc["cases"]] == ["rho_s = 0", "a single captured lamp"]


def test_unknown_stress_case_is_a_usage_error(capsys):
    assert main(["stress", "--case", "nope"]) == 2
    assert "unknown stress case" in capsys.readouterr().err
