"""`refscan plan`: sources, the JSON report, the session's plan, the plots and the mistakes."""

import json

import numpy as np
import pytest

from app.acquisition import planning
from app.cli.main import main
from app.quality import bench
from app.session.store import Session
from estimation.core.rig import RigConfig

SMALL = ["--rows", "64", "--cols", "64"]
KEYS = {"selected", "lamps_for_full_diffuse", "diffuse_coverage", "specular_coverage", "specular_coverage_all60",
        "seconds", "shadows_skipped"}


def run_json(capsys, *argv: str) -> dict:
    """Run refscan with --json and parse stdout."""
    assert main([*argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.fixture
def session_dir(tmp_path):
    """A session holding only the 64x64 range scan of the duck."""
    rig = RigConfig(n_rows=64, n_cols=64)
    s = Session.create(tmp_path / "s", rig, "duck", scene="duck")
    s.write_range(planning.scene_range("duck", rig).astype(np.float32))
    return s.path


def test_plan_scene_json_has_the_table1_keys(capsys):
    rep = run_json(capsys, "plan", "--scene", "sphere", *SMALL)
    assert KEYS <= rep.keys()
    assert rep["selected"] and all(isinstance(p, int) and 0 <= p < 60 for p in rep["selected"])
    for k in ("diffuse_coverage", "specular_coverage", "specular_coverage_all60"):
        assert 0.0 <= rep[k] <= 1.0
    assert rep["specular_coverage"] <= rep["specular_coverage_all60"]
    assert rep["shadows_skipped"] is True and rep["shadow_rays"] == 0
    assert rep["source"] == {"scene": "sphere"}


def test_plan_into_a_session_writes_session_toml_and_logs_it(capsys, session_dir):
    rep = run_json(capsys, "plan", str(session_dir))
    s = Session.open(session_dir)
    assert s.plan == rep["selected"] and len(s.plan) > 0
    assert "[plan]" in (session_dir / "session.toml").read_text()
    logged = [r for r in s.read_log() if r["event"] == "plan"]
    assert logged and logged[-1]["selected"] == rep["selected"]
    assert rep["shadows_skipped"] is False and rep["shadow_rays"] > 0


@pytest.mark.parametrize("argv", [
    ["plan", "/nonexistent/session"],
    ["plan"],
    ["plan", "somewhere", "--scene", "sphere"],
    ["plan", "--scene", "teapot"],
])
def test_bad_source_is_a_one_line_error_with_exit_2(capsys, argv):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("refscan: error:") and err.count("\n") == 1


def test_size_options_are_refused_for_a_session(capsys, session_dir):
    assert main(["plan", str(session_dir), "--rows", "32"]) == 2
    assert "--scene only" in capsys.readouterr().err


def test_bad_config_value_is_a_one_line_error_naming_the_key(capsys, tmp_path):
    cfg = tmp_path / "est.toml"
    cfg.write_text("[local]\nx = 1\n[planner]\nstop_fraction = 2.0\n")
    assert main(["plan", "--scene", "sphere", *SMALL, "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "planner.stop_fraction" in err and err.count("\n") == 1


def test_model_classification_reports_coverage_both_ways(capsys):
    rep = run_json(capsys, "plan", "--scene", "sphere", *SMALL, "--classify", "model")
    both = rep["coverage_by_classification"]
    assert rep["classify"] == "model" and set(both) == {"paper", "model"}
    assert rep["diffuse_coverage"] == pytest.approx(both["model"]["diffuse_coverage"], abs=1e-6)
    assert both["model"]["diffuse_coverage_all60"] > both["paper"]["diffuse_coverage_all60"]
    assert rep["no_diffuse_facing"]["fraction"] == pytest.approx(1.0, abs=1e-12)


def test_uncertainty_planner_reports_scores_and_predicted_sd(capsys):
    rep = run_json(capsys, "plan", "--scene", "sphere", *SMALL, "--planner", "uncertainty")
    u = rep["uncertainty"]
    assert rep["planner"] == "uncertainty" and len(u["scores"]) == len(rep["selected"]) + 1
    assert u["scores"][0] == 1.0 and u["scores"][-1] < 1.0
    assert set(rep["predicted_sd"]) == {"rho_d", "rho_s", "sigma"}
    assert u["paper_rule"]["selected"]


def test_plots_are_written_as_png(capsys, tmp_path):
    fig8, sd = tmp_path / "fig8.png", tmp_path / "sd.png"
    assert main(["plan", "--scene", "vfold", *SMALL, "--plot", str(fig8), "--sd-map", str(sd)]) == 0
    assert "Table 1 row" in capsys.readouterr().out
    for f in (fig8, sd):
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_must_be_png(capsys, tmp_path):
    assert main(["plan", "--scene", "sphere", *SMALL, "--plot", str(tmp_path / "fig.pdf")]) == 2
    assert ".png" in capsys.readouterr().err


def test_bench_plan_reports_medians_per_scene():
    res = bench.bench_plan(RigConfig(), scenes=("sphere",), repeat=2, size=48)
    e = res["scenes"]["sphere"]
    assert res["size"] == "48x48" and len(e["paper"]["seconds_all"]) == 2
    assert e["paper"]["shadows_skipped"] and not e["paper_shadows_forced"]["shadows_skipped"]
    assert "sphere" in bench.format_plan(res)
