"""The refscan command line: simulate, info, demo, and one-line errors for bad input."""

import hashlib
import json

import numpy as np
import pytest

from app.cli.main import main
from app.session.store import Session


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def digest(path):
    return {p.relative_to(path): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(path.rglob("*"))
            if p.is_file()}


@pytest.fixture
def small_session(tmp_path, capsys):
    out = tmp_path / "s"
    code, _, _ = run(capsys, "simulate", "--scene", "sphere", "--lamps", "5,29", "--out", str(out),
                     "--rows", "24", "--cols", "24", "--bounces", "0", "--noise", "none")
    assert code == 0
    return out


def test_simulate_writes_a_session_with_truth(small_session):
    s = Session.open(small_session)
    assert s.captured_lamps() == [5, 29] and s.read_truth() is not None
    assert s.read_capture(5).shape == (24, 24, 3)


def test_info_json_lists_what_the_session_holds(small_session, capsys):
    code, out, _ = run(capsys, "info", str(small_session), "--json")
    info = json.loads(out)
    assert code == 0 and info["captured"] == [5, 29] and info["truth"] is True and info["size"] == [24, 24]


def test_unknown_scene_is_a_one_line_error(tmp_path, capsys):
    code, _, err = run(capsys, "simulate", "--scene", "teapot", "--out", str(tmp_path / "x"))
    assert code == 2 and "unknown scene 'teapot'" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_malformed_rig_config_names_the_key(tmp_path, capsys):
    rig = tmp_path / "rig.toml"
    rig.write_text("[lamps]\npitch = -1.0\n")
    code, _, err = run(capsys, "simulate", "--scene", "sphere", "--rig", str(rig), "--out", str(tmp_path / "x"))
    assert code == 2 and "lamps.pitch" in err and len(err.strip().splitlines()) == 1


def test_simulate_refuses_to_overwrite_a_recorded_session(small_session, capsys):
    before = digest(small_session)
    code, _, err = run(capsys, "simulate", "--scene", "vase", "--lamps", "0", "--out", str(small_session),
                       "--rows", "24", "--cols", "24")
    assert code == 2 and "already exists" in err
    assert digest(small_session) == before


def test_missing_capture_is_named(small_session, capsys):
    (small_session / "captures" / "lamp_029.exr").unlink()
    code, _, err = run(capsys, "info", str(small_session))
    assert code == 2 and "lamp_029.exr" in err and "missing" in err


def test_wrong_image_size_is_named(small_session, capsys):
    from app.session.exr import write_exr
    write_exr(small_session / "captures" / "lamp_005.exr", {"RGB": np.zeros((12, 12, 3), np.float32)})
    code, _, err = run(capsys, "info", str(small_session))
    assert code == 2 and "lamp_005.exr" in err and "(12, 12, 3)" in err


def test_nan_filled_range_image_is_an_error(small_session, capsys):
    from app.session.exr import write_exr
    write_exr(small_session / "range.exr", {"r": np.full((24, 24), np.nan, np.float32)})
    code, _, err = run(capsys, "info", str(small_session))
    assert code == 2 and "range.exr" in err


def test_bad_lamp_list_is_a_one_line_error(tmp_path, capsys):
    code, _, err = run(capsys, "simulate", "--scene", "sphere", "--lamps", "3,99", "--out", str(tmp_path / "x"))
    assert code == 2 and "--lamps" in err


def test_help_lists_every_command(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    for cmd in ("simulate", "info", "estimate", "plan", "demo", "bench"):
        assert cmd in out


@pytest.fixture
def saturated_session(small_session):
    from app.quality.stress import damage_captures, saturate_all
    damage_captures(Session.open(small_session), saturate_all)
    return small_session


def test_estimate_on_an_all_saturated_session_prints_its_table_without_image_errors(saturated_session, capsys):
    code, out, err = run(capsys, "estimate", str(saturated_session), "--methods", "local,radiosity,photon")
    assert code == 0, err
    rows = {line.split()[0]: line.split() for line in out.splitlines() if line.split()[:1] in (["local"],
                                                                                             ["radiosity"], ["photon"])}
    assert set(rows) == {"local", "radiosity", "photon"}
    assert all(r[2] == "-" and r[-1] == "0.00%" for r in rows.values())    # no image error; nothing estimated
    assert Session.open(saturated_session).results_methods() == ["local", "photon", "radiosity"]


def test_estimate_on_the_smallest_session_writes_every_method_s_results(tmp_path, capsys):
    out = tmp_path / "tiny"
    assert run(capsys, "simulate", "--scene", "duck", "--lamps", "0,5,11,20", "--out", str(out), "--rows", "2",
               "--cols", "3", "--spp", "1", "--bounces", "1")[0] == 0
    code, _, err = run(capsys, "estimate", str(out), "--methods", "local,radiosity,photon")
    assert code == 0, err
    assert Session.open(out).results_methods() == ["local", "photon", "radiosity"]


@pytest.mark.parametrize("scene", ["facets", "grooves"])
def test_the_sharp_featured_scenes_simulate_and_estimate_at_64x64(tmp_path, capsys, scene):
    out = tmp_path / scene
    assert run(capsys, "simulate", "--scene", scene, "--lamps", "5,17,29,41,47,54", "--out", str(out), "--rows", "64",
               "--cols", "64", "--spp", "2", "--bounces", "1")[0] == 0
    code, stdout, err = run(capsys, "estimate", str(out))
    assert code == 0, err
    assert Session.open(out).results_methods() == ["local"] and "rho_d err" in stdout


def test_estimate_refuses_a_results_folder_that_is_a_symlink(small_session, tmp_path, capsys):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "report.json").write_text("precious")
    (small_session / "results").mkdir()
    (small_session / "results" / "local").symlink_to(elsewhere)
    code, _, err = run(capsys, "estimate", str(small_session), "--methods", "local")
    assert code == 2
    assert err.count("\n") == 1 and "results/local is a symbolic link" in err
    assert [p.name for p in elsewhere.iterdir()] == ["report.json"]
    assert (elsewhere / "report.json").read_text() == "precious"


SIM = ["--scene", "sphere", "--rows", "16", "--cols", "16", "--bounces", "0"]


@pytest.mark.parametrize("bad,named", [
    (["--spp", "0"], "--spp 0"), (["--bounces", "-1"], "--bounces -1"), (["--seed", "-1"], "--seed -1"),
    (["--rows", "0"], "--rows 0"), (["--cols", "0"], "--cols 0"), (["--rows", "-3"], "--rows -3"),
    (["--rows", "100000", "--cols", "100000"], "100000x100000"),
])
def test_simulate_with_a_bad_number_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, bad, named):
    code, _, err = run(capsys, "simulate", "--lamps", "5", "--out", str(tmp_path / "x"), *SIM, *bad)
    assert code == 2 and err.count("\n") == 1 and named in err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("bad,named", [(["--rows", "0", "--cols", "64"], "--rows 0"),
                                       (["--rows", "64", "--cols", "0"], "--cols 0"),
                                       (["--rows", "100000"], "100000x")])
def test_plan_of_a_scene_with_a_bad_size_is_one_line_exit_2(capsys, bad, named):
    code, out, err = run(capsys, "plan", "--scene", "duck", *bad)
    assert code == 2 and err.count("\n") == 1 and named in err and out == ""


@pytest.mark.parametrize("bad,named", [(["--spp", "0"], "--spp 0"), (["--bounces", "-1"], "--bounces -1"),
                                       (["--seed", "-1"], "--seed -1"), (["--rows", "0"], "--rows 0")])
def test_sim_lab_with_a_bad_number_is_one_line_exit_2(capsys, bad, named):
    code, out, err = run(capsys, "sim-lab", "--scene", "sphere", *bad)
    assert code == 2 and err.count("\n") == 1 and named in err and out == ""


@pytest.mark.parametrize("bad,named", [(["--estimate", "--size", "0"], "--size 0"),
                                       (["--estimate", "--size", "100000"], "100000x100000"),
                                       (["--sim", "--repeat", "0"], "--repeat 0"),
                                       (["--geometry", "--geometry-size", "2"], "--geometry-size 2"),
                                       (["--geometry", "--geometry-size", "100000"], "100000x100000")])
def test_bench_with_a_bad_number_is_one_line_exit_2(capsys, bad, named):
    code, out, err = run(capsys, "bench", *bad)
    assert code == 2 and err.count("\n") == 1 and named in err and out == ""


def test_simulate_records_operator_and_notes_and_info_shows_them(tmp_path, capsys):
    out = tmp_path / "s"
    assert run(capsys, "simulate", "--scene", "sphere", "--lamps", "5", "--out", str(out), "--rows", "8", "--cols",
               "8", "--bounces", "0", "--operator", "R. Mori", "--notes", "test piece")[0] == 0
    code, text, _ = run(capsys, "info", str(out), "--json")
    info = json.loads(text)
    assert code == 0 and (info["operator"], info["notes"]) == ("R. Mori", "test piece") and len(info["id"]) == 36
    assert "operator: R. Mori" in run(capsys, "info", str(out))[1]
