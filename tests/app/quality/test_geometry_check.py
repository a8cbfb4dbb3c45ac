"""`refscan bench --geometry`: the direct model at truth on the range-derived surface against the direct render."""

import json

import numpy as np
import pytest

from app.cli.main import main
from app.quality.geometry_check import (
    TOLERANCES,
    bench_geometry,
    check_scene,
    format_geometry,
    normal_error_deg,
    relative_error,
)
from estimation.core.rig import RigConfig
from sim.scenes import SCENE_NAMES

RIG = RigConfig(n_rows=128, n_cols=128)


def test_relative_error_is_the_worst_channel():
    sim = np.array([[1.0, 2.0, 4.0]])
    model = np.array([[1.0, 2.02, 4.0]])
    assert relative_error(model, sim)[0] == pytest.approx(0.01)


def test_relative_error_of_a_pair_lit_on_one_side_only_is_one():
    assert relative_error(np.array([[0.5, 0.5, 0.5]]), np.zeros((1, 3)))[0] == 1.0
    assert relative_error(np.zeros((1, 3)), np.array([[0.5, 0.5, 0.5]]))[0] == 1.0
    assert relative_error(np.zeros((1, 3)), np.zeros((1, 3)))[0] == 0.0


def test_normal_error_is_the_angle_in_degrees():
    a = np.array([[0.0, 0.0, 1.0]])
    b = np.array([[np.sin(np.radians(0.1)), 0.0, np.cos(np.radians(0.1))]])
    assert normal_error_deg(a, b)[0] == pytest.approx(0.1, rel=1e-9)


def test_sphere_direct_model_at_truth_matches_the_direct_render_at_most_lit_pixels():
    # measured at 128x128 with the crease-aware normals: 100 % within 0.5 % (with the grid's vertex normals 90.2 %:
    # the rows next to the poles' depth edges, where those normals tilted by 0.2-2.5 degrees)
    c = check_scene("sphere", RIG)
    assert c.lit > 40_000 and c.lit_without_point < 0.01 * c.lit
    assert c.within["0.5%"] >= 0.999 and c.within["2%"] >= 0.999
    assert c.rel_median < 5e-4
    assert c.normal_error_deg["median"] < 0.02


def test_flat_faces_of_vfold_are_exact_and_the_misses_are_few():
    # measured at 128x128: 98.96 % within 0.5 % (95.8 % with the grid's vertex normals; the misses left: the pixels
    # whose hit lies on the block's right-angled corner lines, which fit both faces), median 0
    c = check_scene("vfold", RIG)
    assert c.rel_median < 1e-9 and c.normal_error_deg["median"] < 1e-6
    assert c.within["0.5%"] >= 0.989


@pytest.mark.parametrize("name,bound", [("vgroove", 0.998), ("facets", 0.958), ("grooves", 0.862)])
def test_creased_scenes_report_their_share_and_worst_pixels(name, bound):
    # bound: the share within 0.5 % measured at 128x128 with the crease-aware normals (99.89, 95.89, 86.29 %; with
    # the grid's vertex normals 90.4, 57.4, 79.2 %), rounded down
    c = check_scene(name, RIG)
    assert c.lit > 10_000
    shares = [c.within[f"{100 * t:g}%"] for t in TOLERANCES]
    assert shares == sorted(shares) and shares[0] >= bound
    rel = [w["rel"] for w in c.worst]
    assert len(rel) == 8 and rel == sorted(rel, reverse=True) and rel[-1] > 0.02
    assert all(0 <= w["row"] < 128 and 0 <= w["col"] < 128 and w["lamp"] in c.lamps for w in c.worst)


def test_bench_geometry_gives_the_documented_keys_and_a_table():
    res = bench_geometry(RigConfig(), scenes=("sphere", "grooves"), size=32)
    assert res["size"] == "32x32" and res["tolerances"] == ["0.5%", "1%", "2%"]
    entry = res["scenes"]["grooves"]
    assert set(entry) == {"size", "lamps", "surface_points", "lit", "lit_without_point", "model_only", "within",
                          "rel_median", "rel_p90", "rel_max", "worst", "normal_error_deg", "normal_error_interior_deg",
                          "seconds"}
    assert set(entry["normal_error_deg"]) == set(entry["normal_error_interior_deg"]) == {"median", "p90", "p99", "max"}
    text = format_geometry(res)
    assert "sphere" in text and "grooves" in text and "<=0.5%" in text


def test_bench_geometry_cli_checks_every_scene(capsys):
    assert main(["bench", "--geometry", "--geometry-size", "24", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"machine", "geometry", "peak_rss_mb"}
    assert list(out["geometry"]["scenes"]) == list(SCENE_NAMES)


def test_range_noise_moves_the_surface_and_the_direct_model_stays_near_the_noise_free_one_on_flat_faces():
    # issue 21 asks >= 95 % within 2 % under 0.2 mm of range noise; measured on vfold at 128x128: 89.6 % (not met,
    # docs/simulator.md; the normals' median error 0.37 degrees, about what a 7x7 window averages)
    c = check_scene("vfold", RIG, range_noise_sd=2e-4)
    exact = check_scene("vfold", RIG)
    assert c.normal_error_deg["median"] > exact.normal_error_deg["median"] + 0.05     # the noise is there
    assert c.within["2%"] >= 0.89 and c.normal_error_interior_deg["median"] < 0.4


def test_bench_geometry_records_its_range_noise():
    res = bench_geometry(RigConfig(), scenes=("sphere",), size=32, range_noise_sd=1e-4)
    assert res["range_noise"] == 1e-4 and "range noise 0.1 mm" in format_geometry(res)


def test_a_negative_geometry_range_noise_is_refused_with_one_line(capsys):
    assert main(["bench", "--geometry", "--geometry-range-noise", "-1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--geometry-range-noise -1.0 is invalid" in err
