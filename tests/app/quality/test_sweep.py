"""refscan bench --sweep: every method's knob swept on a session, with the error-against-time plot."""

import json

from app.acquisition.simulate import SimOptions, simulate_session
from app.cli.main import main
from app.quality.sweep import SWEEPS
from estimation.core.rig import RigConfig


def test_sweep_of_a_session_reports_each_setting_and_plots(tmp_path, capsys, monkeypatch):
    from app.quality import sweep
    monkeypatch.setitem(sweep.SWEEPS, "photon", ("photon", "photons", (5_000, 20_000)))
    s = simulate_session(tmp_path / "s", "vfold", [17, 29, 41, 5], RigConfig(n_rows=32, n_cols=32),
                         SimOptions(spp=4, bounces=2, noise="default"))
    before = sorted(p.name for p in s.path.rglob("*"))
    plot = tmp_path / "pareto.png"
    assert main(["bench", "--sweep", str(s.path), "--plot", str(plot), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)["sweep"]
    for m, r in out["methods"].items():
        assert r["knob"].endswith(sweep.SWEEPS[m][1])
        assert len(r["points"]) == len(sweep.SWEEPS[m][2])
        assert all(p["method_s"] >= 0 and p["relative_rmse"] is not None for p in r["points"])
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in s.path.rglob("*")) == before   # the recorded session is left untouched


def test_every_method_has_a_sweep():
    from app.methods.pipeline import METHODS
    assert set(METHODS) <= set(SWEEPS)
