"""MethodReport: report.json read back and written again unchanged, older reports, malformed ones, the CLI's JSON."""

import contextlib
import io
import json

import pytest

from app.acquisition.simulate import SimOptions, simulate_session
from app.cli.main import main
from app.methods.method_report import MethodReport, ReportError
from app.session.store import Session
from estimation.core.rig import RigConfig

RIG = RigConfig(n_rows=24, n_cols=24)
LAMPS = [5, 17, 29, 41, 53, 18, 30, 26]
METHODS = ("local", "radiosity", "photon")

# The keys `refscan estimate --json` printed (and report.json held) on main's code before MethodReport, for this
# concave session, in their order: the common fields, each method's own, then the errors; the keys added since
# (diffuse_coverage, specular_coverage, floors: issue 22) come after those they sit beside.
COMMON = ["method", "session", "size", "lamps", "wall_s", "shadow_rays", "pruned", "full_path", "dropped_lamps",
          "skipped", "coverage", "diffuse_coverage", "specular_coverage"]
TOP_KEYS = {
    "local": COMMON + ["variant", "image_error", "truth_error", "floors"],
    "radiosity": COMMON + ["variant", "per_column", "albedo_rule", "depth_jump", "form_factors", "interreflection",
                           "solver", "interreflection_skipped", "not_modelled", "flag_notes", "image_error",
                           "truth_error", "floors"],
    "photon": COMMON + ["initial", "variant", "photons_per_lamp", "iterations", "best_iteration", "iterations_run",
                        "points_by_iteration", "photons", "interreflection", "interreflection_skipped", "flag_notes",
                        "table3", "image_error", "truth_error", "floors"],
}
STATS = ["rmse", "mean_abs", "mean_rel", "n"]
PARAM_KEYS = {"rho_d": STATS + ["R", "G", "B"], "rho_s": STATS + ["R", "G", "B"], "sigma": STATS}


@pytest.fixture(scope="module")
def estimated(tmp_path_factory):
    """A small concave (vfold) and convex (sphere) session, each estimated with every method by `refscan estimate
    --json`: the session and the parsed output per scene."""
    root = tmp_path_factory.mktemp("method-report")
    out = {}
    for scene, bounces in (("vfold", 1), ("sphere", 0)):
        s = simulate_session(root / scene, scene, LAMPS, RIG, SimOptions(spp=2, bounces=bounces, noise="default",
                                                                          seed=1))
        printed = io.StringIO()
        with contextlib.redirect_stdout(printed):
            assert main(["estimate", str(s.path), "--methods", ",".join(METHODS), "--json"]) == 0
        out[scene] = (s, json.loads(printed.getvalue()))
    return out


def recorded(session: Session, method: str) -> dict:
    return json.loads((session.path / "results" / method / "report.json").read_text(encoding="utf-8"))


def key_order(x: object) -> object:
    """The keys of nested dicts, in order (lists: the distinct key layouts of their elements)."""
    if isinstance(x, dict):
        return [(k, key_order(v)) for k, v in x.items()]
    if isinstance(x, list):
        out: list = []
        for v in x:
            k = key_order(v)
            if k not in out:
                out.append(k)
        return out
    return None


@pytest.mark.parametrize("scene", ["vfold", "sphere"])
def test_a_recorded_report_comes_back_unchanged_with_its_key_order(estimated, scene):
    s, _ = estimated[scene]
    for m in METHODS:
        data = recorded(s, m)
        again = MethodReport.from_json(data).to_json()
        assert again == data, m
        assert key_order(again) == key_order(data), m


def test_estimate_json_has_the_keys_main_printed_in_their_order(estimated):
    _, out = estimated["vfold"]
    assert list(out) == list(METHODS)
    for m in METHODS:
        r = out[m]
        assert list(r) == TOP_KEYS[m], m
        assert list(r["coverage"]) == ["estimated", "window_filled", "column_interpolated", "not_estimable"]
        assert list(r["image_error"]) == ["mean", "variance", "relative_rmse", "per_lamp"]
        assert all(list(e) == ["mean", "variance", "scale_255"] for e in r["image_error"]["per_lamp"])
        for which in ("estimated", "all"):
            te = r["truth_error"][which]
            assert {k: list(v) for k, v in te.items()} == PARAM_KEYS, (m, which)
            assert all(list(te[p][c]) == STATS for p in ("rho_d", "rho_s") for c in "RGB")


@pytest.mark.parametrize("scene", ["vfold", "sphere"])
def test_estimate_json_is_the_report_json_it_wrote(estimated, scene):
    s, out = estimated[scene]
    for m in METHODS:
        assert out[m] == recorded(s, m), m
        assert key_order(out[m]) == key_order(recorded(s, m)), m


def test_skipped_stages_keep_their_saving_and_how_it_was_found(estimated):
    s, out = estimated["sphere"]
    entries = [e for m in METHODS for e in out[m]["skipped"]]
    assert entries and all(list(e) == ["stage", "why", "saved_s", "saved_how"] for e in entries)
    rep = MethodReport.from_json(recorded(s, "local"))
    assert rep.skipped[0].stage == "shadow rays" and rep.skipped[0].saved_how is not None


def test_a_stage_without_a_measured_saving_writes_neither_key():
    data = {"method": "radiosity", "skipped": [{"stage": "interreflection", "why": "convex"}]}
    assert MethodReport.from_json(data).to_json()["skipped"] == [{"stage": "interreflection", "why": "convex"}]


def test_a_failed_saving_estimate_keeps_its_null_and_reason():
    entry = {"stage": "photon mapping", "why": "convex", "saved_s": None, "saved_how": "not estimated: failed"}
    assert MethodReport.from_json({"method": "photon", "skipped": [entry]}).to_json()["skipped"] == [entry]


def test_truth_rel_is_the_estimated_pixels_mean_relative_error(estimated):
    s, _ = estimated["vfold"]
    data = recorded(s, "local")
    rep = MethodReport.from_json(data)
    for name in ("rho_d", "rho_s", "sigma"):
        assert rep.truth_rel(name) == data["truth_error"]["estimated"][name]["mean_rel"]
        assert rep.truth_rel(name, "all") == data["truth_error"]["all"][name]["mean_rel"]
    assert rep.truth("rho_d").channels[1].n == data["truth_error"]["estimated"]["rho_d"]["G"]["n"]


def test_truth_rel_is_none_without_truth():
    assert MethodReport.from_json({"method": "local", "truth_error": None}).truth_rel("rho_d") is None


def test_an_older_report_without_the_newer_fields_reads(estimated):
    s, _ = estimated["sphere"]
    data = recorded(s, "local")
    for key in ("pruned", "full_path", "dropped_lamps", "shadow_rays", "coverage", "truth_error", "diffuse_coverage",
                "specular_coverage", "floors"):
        data.pop(key)
    data["skipped"] = [{"stage": e["stage"], "why": e["why"]} for e in data["skipped"]]
    rep = MethodReport.from_json(data)
    assert rep.pruned is None and rep.full_path is None and rep.dropped_lamps == () and rep.coverage is None
    assert rep.truth_error is None and rep.truth_rel("rho_d") is None
    assert rep.diffuse_coverage is None and rep.specular_coverage is None and rep.floors is None
    assert rep.skipped[0].saved_s is None and rep.skipped[0].saved_how is None
    assert rep.lamps == tuple(data["lamps"]) and rep.total_s == data["wall_s"]["total"]
    assert rep.extra == {"variant": data["variant"]}


def test_a_report_with_only_its_method_reads_with_defaults():
    rep = MethodReport.from_json({"method": "II", "rmse": 0.01})
    assert rep.method == "II" and rep.wall_s == {} and rep.total_s is None and rep.image_error is None
    assert rep.skipped == () and rep.extra == {"rmse": 0.01}


@pytest.mark.parametrize("data,field", [
    ([1, 2], "a JSON object"),
    ({"wall_s": {}}, "'method' is missing"),
    ({"method": "local", "wall_s": {"total": "slow"}}, "wall_s.total"),
    ({"method": "local", "skipped": ["shadow rays"]}, "skipped[0]"),
    ({"method": "local", "image_error": {"mean": "x"}}, "image_error.mean"),
    ({"method": "local", "truth_error": {"estimated": {}}}, "truth_error.estimated"),
    ({"method": "local", "coverage": {"estimated": 1.0}}, "coverage"),
    ({"method": "local", "lamps": [1, "2"]}, "lamps[1]"),
    ({"method": "local", "pruned": "yes"}, "pruned"),
])
def test_a_malformed_report_is_a_one_line_error_naming_the_field(data, field):
    with pytest.raises(ReportError) as e:
        MethodReport.from_json(data, source="results/local/report.json")
    text = str(e.value)
    assert len(text.splitlines()) == 1 and text.startswith("results/local/report.json: ") and field in text
