"""refscan (the public API): the worked example equals the CLI, method I on bare arrays equals the session run."""

from __future__ import annotations

import runpy
from pathlib import Path

import numpy as np
import pytest

import refscan
from app.cli.main import main
from app.methods.prepared import prepare
from estimation.core.rig import lamp_positions
from refscan.apidoc import api_markdown

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def example(tmp_path_factory) -> dict:
    """docs/example_api.py run as a script would run it, its results."""
    out = tmp_path_factory.mktemp("example")
    return runpy.run_path(str(ROOT / "docs" / "example_api.py"))["main"](out)


def test_the_worked_example_gives_exactly_the_maps_of_the_cli(example, tmp_path, capsys):
    ns = runpy.run_path(str(ROOT / "docs" / "example_api.py"))
    out = tmp_path / "cli"
    lamps = ",".join(map(str, ns["LAMPS"]))
    size = str(ns["SIZE"])
    assert main(["simulate", "--scene", "duck", "--lamps", lamps, "--rows", size, "--cols", size, "--spp", "4",
                 "--bounces", "1", "--seed", "3", "--out", str(out)]) == 0
    assert main(["estimate", str(out), "--methods", "local,radiosity"]) == 0
    cli = refscan.open_session(out)
    for method, r in example.items():
        mine = refscan.read_results(cli, method)
        for key in ("rho_d", "rho_s", "sigma"):
            np.testing.assert_array_equal(r.params[key], mine.params[key], err_msg=f"{method} {key}")
        np.testing.assert_array_equal(r.flags, mine.flags)


def test_method_one_on_bare_arrays_matches_the_session_run(example, tmp_path):
    session = refscan.open_session(Path(example["local"].report.session))
    prep = prepare(session)
    obs, rig = prep.obs, session.rig
    arrays = dict(points=np.array(obs.points), normals=np.array(obs.normals), view=np.array(obs.view),
                  lamp_positions=lamp_positions(rig)[obs.lamps][:, obs.pixels % rig.n_cols],
                  images=np.array(prep.images), intensity=rig.intensity * rig.lamp_gains[obs.lamps],
                  shadowed=np.array(obs.shadowed), reliable_normals=np.array(obs.interior))
    got = refscan.estimate_local_arrays(**arrays, theta_th1_deg=rig.theta_th1_deg, theta_th2_deg=rig.theta_th2_deg,
                                        sensor=rig.sensor)
    res = example["local"]
    rows, cols = np.divmod(obs.pixels, rig.n_cols)
    # a session's grid steps after the fit, which bare arrays have no grid for, are compared by their flag alone:
    # low-confidence normals take rho_d from their face; a pixel without its own lobe takes rho_d from its own
    # observations with a lobe from its neighbours or its material (the robust variant)
    grid_step = refscan.NOTE_LOW_NORMAL_CONFIDENCE | refscan.NOTE_LOBE_FROM_NEIGHBOURS
    unsure = (res.flags[rows, cols] & grid_step) != 0
    assert (refscan.diffuse_state(res.flags[rows, cols])[unsure] != refscan.ESTIMATED).sum() > 0
    own = (refscan.diffuse_state(res.flags[rows, cols]) == refscan.ESTIMATED) & (got.diffuse_state == refscan.ESTIMATED)
    assert own.sum() >= 40                                  # enough points to compare (measured 44 at 48x48)
    np.testing.assert_allclose(got.rho_d[own], res.params["rho_d"][rows, cols][own], rtol=1e-5, atol=1e-7)
    assert np.array_equal((got.diffuse_state == refscan.ESTIMATED)[~unsure],
                          (refscan.diffuse_state(res.flags[rows, cols]) == refscan.ESTIMATED)[~unsure])


def test_arrays_of_the_wrong_shape_are_named():
    n = np.zeros((4, 3))
    with pytest.raises(ValueError, match=r"lamp_positions \[P, N, 3\]"):
        refscan.estimate_local_arrays(n, n, n, np.zeros((2, 5, 3)), np.zeros((2, 4, 3)))


def test_every_public_name_is_documented_in_docs_api_md():
    assert (ROOT / "docs" / "api.md").read_text(encoding="utf-8") == api_markdown()
    assert all(f"`{name}" in api_markdown() for name in refscan.__all__)


def test_export_writes_a_result_another_reader_opens(example, tmp_path):
    import trimesh

    session = refscan.open_session(Path(example["local"].report.session))
    done = refscan.export(session, "local", "ply", tmp_path / "ply")
    mesh = trimesh.load(done.out / done.files[0], process=False)
    assert done.format == "ply" and len(mesh.vertices) == done.vertices > 0
