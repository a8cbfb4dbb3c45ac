"""`refscan report`: report.md and its figures, held-out lamps, and recorded data left untouched."""

import hashlib
import json
import shutil

import numpy as np
import PIL.Image
import pytest

from app.acquisition.simulate import SimOptions, simulate_session
from app.cli.main import main
from app.methods.events import Stage
from app.methods.pipeline import METHODS, estimate_session, estimation_config_from_dict
from app.quality.report import write_report
from app.session.store import Session
from estimation.core.rig import RigConfig

RIG = RigConfig(n_rows=48, n_cols=48)
FAST = {"photon": {"photons": 20000, "joint_iterations": 3}, "radiosity": {"rays_per_patch": 16}}


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A duck with two held-out lamps, estimated with every registered method (small knobs)."""
    s = simulate_session(tmp_path_factory.mktemp("report") / "duck", "duck", [5, 17, 29, 41, 53, 18, 30], RIG,
                         SimOptions(spp=4, bounces=2, seed=2), held_out=[28, 31])
    estimate_session(s, list(METHODS), estimation_config_from_dict(FAST), savings=False)
    return s


def digest(root):
    """sha256 of every file outside the report directory."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and "report" not in p.relative_to(root).parts[:1]}


def test_report_has_every_section_and_figure_and_touches_no_recorded_file(session):
    before = digest(session.path)
    out = write_report(session.path, cfg=estimation_config_from_dict(FAST))
    assert digest(session.path) == before
    md = out.path.read_text()
    assert out.path.parent == session.path / "report"
    for section in ("Table 3", "Parameter error against truth.exr", "Held-out lamps", "Wall time per stage",
                    "Stages left out", "Figures"):
        assert section in md, section
    names = {p.name for p in out.figures}
    assert {"fig_wall_time.png", "fig_error_vs_time.png", "fig_difference.png", "fig_difference_heldout.png",
            "fig_relit.png"} <= names
    assert {f"fig_params_{m}.png" for m in METHODS} <= names
    if "photon" in METHODS:
        assert "fig_iterations_photon.png" in names
    for p in out.figures:
        with PIL.Image.open(p) as im:
            assert im.format == "PNG" and min(im.size) > 100
        assert f"]({p.name})" in md
    assert md.count("Normalis") + md.count("normalis") + md.count("divided by") >= 1
    assert not any(p.name.startswith(".") for p in out.path.parent.iterdir())       # no temp files left


def test_the_report_sends_its_stages_as_events_one_per_figure_ending_done(session, tmp_path):
    seen = []
    out = write_report(session.path, tmp_path / "r", estimation_config_from_dict(FAST), events=seen.append)
    assert {e.stage for e in seen[:-1]} == {Stage.REPORT} and seen[-1].final
    assert [e.message for e in seen if e.message.startswith("wrote fig_")] == [f"wrote {p.name}" for p in out.figures]
    fractions = [e.fraction for e in seen]
    assert all(b >= a for a, b in zip(fractions, fractions[1:], strict=False)) and fractions[-1] == 1.0
    assert max(fractions[:-1]) <= 0.95


def test_held_out_errors_are_finite_and_scale_invariant_psnr_is_not_worse(session):
    out = write_report(session.path, cfg=estimation_config_from_dict(FAST))
    held = out.summary["held_out"]
    assert set(held) == set(METHODS)
    for m, h in held.items():
        assert h["lamps"] == [28, 31]
        assert 0 < h["relative_rmse"] < 1 and np.isfinite(h["psnr"]) and h["si_psnr"] >= h["psnr"] - 1e-9, m
        assert h["n"] > 500


def test_report_refuses_to_write_into_recorded_data(session, tmp_path, capsys):
    for bad in (session.path, session.path / "results", session.path / "captures" / "x"):
        assert main(["report", str(session.path), "--out", str(bad)]) == 2
        assert "recorded data" in capsys.readouterr().err
    assert main(["report", str(session.path), "--out", str(tmp_path / "elsewhere")]) == 0
    assert (tmp_path / "elsewhere" / "report.md").is_file()


def test_report_without_results_says_so(tmp_path):
    s = simulate_session(tmp_path / "bare", "sphere", [29], RigConfig(n_rows=24, n_cols=24),
                         SimOptions(spp=1, bounces=0))
    out = write_report(Session.open(s.path).path)
    assert "No method has results yet" in out.path.read_text() and not out.figures


def test_a_malformed_report_json_is_a_one_line_error_naming_the_file(session, tmp_path, capsys):
    copy = tmp_path / "copy"
    shutil.copytree(session.path, copy)
    file = copy / "results" / "local" / "report.json"
    data = json.loads(file.read_text())
    data["skipped"] = ["shadow rays"]
    file.write_text(json.dumps(data))
    assert main(["report", str(copy), "--out", str(tmp_path / "out")]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if not line.startswith("report: ")]  # progress
    assert len(errors) == 1 and errors[0].startswith("refscan: error: ") and str(file) in errors[0]
    assert "skipped[0]" in errors[0]
