"""app/session/store.py: the recorded session directory, its validation and its messages."""

from __future__ import annotations

import hashlib
import json
import re
import tomllib

import numpy as np
import OpenEXR
import pytest

from app.session.exr import write_exr
from app.session.store import Session, SessionError, capture_file, toml_dumps
from estimation.core.rig import RigConfig

ROWS, COLS = 8, 6


@pytest.fixture
def rig() -> RigConfig:
    return RigConfig().with_size(ROWS, COLS)


def _range() -> np.ndarray:
    r = np.full((ROWS, COLS), 0.1, dtype=np.float32)
    r[0, 0] = np.nan
    return r


def _rgb(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).random((ROWS, COLS, 3), dtype=np.float32)


def _session(tmp_path, rig, **kw) -> Session:
    s = Session.create(tmp_path / "s", rig, "spot", **kw)
    s.write_range(_range())
    return s


def _edit_manifest(path, old: str, new: str) -> None:
    file = path / "session.toml"
    text = file.read_text()
    assert old in text
    file.write_text(text.replace(old, new, 1))


def test_create_open_round_trip(tmp_path, rig):
    s = _session(tmp_path, rig, scene="spot", seed=42, extra={"render": {"spp": 64, "noise": "default"}})
    s.set_plan([17, 5, 30])
    s.set_held_out([59])
    s.write_capture(17, _rgb(1), exposure=0.5)
    s.write_capture(5, _rgb(2))
    t = Session.open(tmp_path / "s", verify=True)
    assert t.rig == rig
    assert (t.object_name, t.scene, t.seed) == ("spot", "spot", 42)
    assert t.plan == [17, 5, 30] and t.held_out == [59]
    assert t.captured_lamps() == [5, 17]
    assert t.capture_entry(17)["exposure"] == 0.5
    assert np.array_equal(t.read_capture(17), _rgb(1))
    assert np.array_equal(t.read_range(), _range(), equal_nan=True)
    assert t.manifest["render"] == {"spp": 64, "noise": "default"}


def test_manifest_session_table_has_required_keys(tmp_path, rig):
    s = _session(tmp_path, rig)
    data = tomllib.loads((s.path / "session.toml").read_text())
    assert data["session"]["format_version"] == 1
    assert data["session"]["software_version"]
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z", data["session"]["created"])
    assert data["rig"] == rig.to_toml_dict()


def test_capture_entry_records_file_sha256_and_time(tmp_path, rig):
    s = _session(tmp_path, rig)
    s.write_capture(17, _rgb())
    entry = tomllib.loads((s.path / "session.toml").read_text())["captures"]["lamp_017"]
    assert entry["file"] == "captures/lamp_017.exr"
    assert re.fullmatch(r"[0-9a-f]{64}", entry["sha256"])
    assert entry["captured"].endswith("Z")


def test_open_reports_missing_capture_by_name(tmp_path, rig):
    s = _session(tmp_path, rig)
    s.write_capture(17, _rgb())
    (s.path / "captures" / "lamp_017.exr").unlink()
    with pytest.raises(SessionError, match=r"^session .*/s: capture captures/lamp_017\.exr is missing$"):
        Session.open(s.path)


def test_open_reports_wrong_capture_size(tmp_path, rig):
    s = _session(tmp_path, rig)
    s.write_capture(5, _rgb())
    write_exr(s.path / capture_file(5), {"RGB": np.zeros((4, 4, 3), dtype=np.float32)})
    expected = f"session {s.path}: captures/lamp_005.exr has shape (4, 4, 3); expected ({ROWS}, {COLS}, 3)"
    with pytest.raises(SessionError) as e:
        Session.open(s.path)
    assert str(e.value) == expected


def test_write_capture_refuses_wrong_size(tmp_path, rig):
    s = _session(tmp_path, rig)
    with pytest.raises(SessionError, match=re.escape(f"has shape (2, 2, 3); expected ({ROWS}, {COLS}, 3)")):
        s.write_capture(5, np.zeros((2, 2, 3)))
    assert s.captured_lamps() == []


def test_open_refuses_nan_filled_range_naming_range_exr(tmp_path, rig):
    s = _session(tmp_path, rig)
    write_exr(s.path / "range.exr", {"r": np.full((ROWS, COLS), np.nan, dtype=np.float32)})
    with pytest.raises(SessionError, match=r"^session .*: range\.exr is NaN everywhere$"):
        Session.open(s.path)


def test_open_requires_range_unless_told_not_to(tmp_path, rig):
    s = Session.create(tmp_path / "s", rig, "spot")
    with pytest.raises(SessionError, match=r"range\.exr is missing"):
        Session.open(s.path)
    assert Session.open(s.path, require_range=False).object_name == "spot"


def test_open_reports_range_without_channel_r(tmp_path, rig):
    s = _session(tmp_path, rig)
    write_exr(s.path / "range.exr", {"z": _range()})
    with pytest.raises(SessionError, match=r"range\.exr lacks channel\(s\) r"):
        Session.open(s.path)


def test_open_reports_bad_rig_value_naming_the_key(tmp_path, rig):
    s = _session(tmp_path, rig)
    _edit_manifest(s.path, "pitch = 0.05", "pitch = -1.0")
    with pytest.raises(SessionError, match=r"^session .*: session\.toml: .*lamps\.pitch = -1\.0 is invalid"):
        Session.open(s.path)


def test_open_refuses_unsupported_format_version(tmp_path, rig):
    s = _session(tmp_path, rig)
    _edit_manifest(s.path, "format_version = 1", "format_version = 2")
    with pytest.raises(SessionError, match="format_version 2 is not supported"):
        Session.open(s.path)


def test_open_reports_invalid_toml(tmp_path, rig):
    s = _session(tmp_path, rig)
    (s.path / "session.toml").write_text("[session\n")
    with pytest.raises(SessionError, match=r"session\.toml is not valid TOML"):
        Session.open(s.path)


def test_open_reports_missing_manifest(tmp_path):
    (tmp_path / "s").mkdir()
    with pytest.raises(SessionError, match=r"session\.toml is missing"):
        Session.open(tmp_path / "s")


def test_open_reports_incomplete_truth_channels(tmp_path, rig):
    s = _session(tmp_path, rig)
    write_exr(s.path / "truth.exr", {"rho_d": _rgb(), "rho_s": _rgb()})
    with pytest.raises(SessionError, match=r"truth\.exr lacks channel\(s\) sigma"):
        Session.open(s.path)


def test_create_refuses_non_empty_directory_and_keeps_its_files(tmp_path, rig):
    d = tmp_path / "s"
    d.mkdir()
    (d / "precious.txt").write_text("keep me")
    with pytest.raises(SessionError, match="already exists;"):
        Session.create(d, rig, "spot")
    assert sorted(p.name for p in d.iterdir()) == ["precious.txt"]
    assert (d / "precious.txt").read_text() == "keep me"


def test_create_with_overwrite_moves_old_session_aside(tmp_path, rig):
    old = _session(tmp_path, rig)
    old.write_capture(3, _rgb())
    new = Session.create(old.path, rig, "bunny", overwrite=True)
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("s.replaced-")]
    assert len(aside) == 1 and (aside[0] / "captures" / "lamp_003.exr").is_file()
    assert new.captured_lamps() == [] and new.object_name == "bunny"


def test_verify_capture_detects_a_modified_file(tmp_path, rig):
    s = _session(tmp_path, rig)
    s.write_capture(17, _rgb())
    assert s.verify_capture(17)
    write_exr(s.path / capture_file(17), {"RGB": _rgb(99)})
    assert not s.verify_capture(17)
    with pytest.raises(SessionError, match="does not match its sha256"):
        Session.open(s.path, verify=True)


def _with_damaged_capture(tmp_path, rig) -> tuple[Session, bytes]:
    """A session planning 9, 4, 7 whose capture of lamp 4 was cut in half after it was recorded."""
    s = _session(tmp_path, rig)
    s.set_plan([9, 4, 7])
    s.write_capture(9, _rgb(1))
    s.write_capture(4, _rgb(2))
    file = s.path / capture_file(4)
    file.write_bytes(file.read_bytes()[:100])
    return s, file.read_bytes()


def test_open_refuses_an_unreadable_capture_unless_damaged_ok(tmp_path, rig):
    s, _ = _with_damaged_capture(tmp_path, rig)
    with pytest.raises(SessionError, match=r"captures/lamp_004\.exr: not a readable OpenEXR file"):
        Session.open(s.path)


def test_open_damaged_ok_counts_an_altered_capture_as_not_done(tmp_path, rig):
    s, _ = _with_damaged_capture(tmp_path, rig)
    t = Session.open(s.path, damaged_ok=True)
    assert list(t.damaged_captures()) == [4] and "does not match its sha256" in t.damaged_captures()[4]
    assert t.pending_lamps() == [4, 7]


def test_open_damaged_ok_counts_a_listed_capture_whose_file_is_gone_as_not_done(tmp_path, rig):
    s, _ = _with_damaged_capture(tmp_path, rig)
    (s.path / capture_file(9)).unlink()
    t = Session.open(s.path, damaged_ok=True)
    assert t.damaged_captures()[9] == "captures/lamp_009.exr is missing" and t.pending_lamps() == [9, 4, 7]


def test_set_aside_damaged_renames_the_file_drops_the_entry_and_logs_it(tmp_path, rig):
    s, damaged = _with_damaged_capture(tmp_path, rig)
    t = Session.open(s.path, damaged_ok=True)
    assert t.set_aside_damaged([4, 7]) == [4]
    (aside,) = (s.path / "captures").glob("lamp_004.exr.damaged-*")
    assert aside.read_bytes() == damaged and not (s.path / capture_file(4)).exists()
    assert Session.open(s.path).captured_lamps() == [9] and t.damaged_captures() == {}
    record = t.read_log()[-1]
    assert (record["event"], record["lamp"], record["aside"]) == ("capture_set_aside", 4, f"captures/{aside.name}")


def test_a_damaged_capture_set_aside_and_written_again_is_done(tmp_path, rig):
    s, _ = _with_damaged_capture(tmp_path, rig)
    t = Session.open(s.path, damaged_ok=True)
    t.set_aside_damaged([4])
    t.write_capture(4, _rgb(2))
    assert Session.open(s.path, verify=True).pending_lamps() == [7]


def test_pending_lamps_skips_done_captures_in_plan_order(tmp_path, rig):
    s = _session(tmp_path, rig)
    s.set_plan([9, 4, 7])
    s.write_capture(4, _rgb())
    assert Session.open(s.path).pending_lamps() == [9, 7]


def test_set_plan_refuses_out_of_range_lamp(tmp_path, rig):
    s = _session(tmp_path, rig)
    with pytest.raises(SessionError, match=r"plan\.lamps contains 60"):
        s.set_plan([1, 60])


def test_truth_round_trip(tmp_path, rig):
    s = _session(tmp_path, rig)
    assert s.read_truth() is None
    sigma = _rgb(3)[..., 0]
    s.write_truth(_rgb(1), _rgb(2), sigma)
    rho_d, rho_s, sig = Session.open(s.path).read_truth()
    assert np.array_equal(rho_d, _rgb(1)) and np.array_equal(rho_s, _rgb(2)) and np.array_equal(sig, sigma)


def test_results_round_trip(tmp_path, rig):
    s = _session(tmp_path, rig)
    flags = np.arange(ROWS * COLS, dtype=np.uint32).reshape(ROWS, COLS)
    params = {"rho_d": _rgb(1), "rho_s": _rgb(2), "sigma": _rgb(3)[..., 0]}
    s.write_results("II", params, flags, {"rmse": 0.01, "skipped": ["shadow rays"], "bad": float("nan")})
    res = s.read_results("II")
    assert np.array_equal(res.flags, flags) and res.flags.dtype == np.uint32
    assert all(np.array_equal(res.params[k], v) for k, v in params.items())
    assert res.report == {"rmse": 0.01, "skipped": ["shadow rays"], "bad": None}
    assert s.results_methods() == ["II"]


def test_log_round_trip(tmp_path, rig):
    s = _session(tmp_path, rig)
    s.log("capture_done", lamp=17, seconds=np.float64(1.5), lamps=np.array([1, 2]))
    records = s.read_log()
    assert records[0]["event"] == "session_created"
    assert {k: v for k, v in records[-1].items() if k != "t"} == {
        "event": "capture_done", "lamp": 17, "seconds": 1.5, "lamps": [1, 2]}
    assert records[-1]["t"].endswith("Z")


TORN = '{"t": "2025-01-01T00:00:00.000Z", "ev'


def _torn(s: Session, fragment: str = TORN) -> None:
    """Leave the log as a kill -9 in the middle of an append would: an unterminated fragment of a line."""
    with open(s.path / "log.jsonl", "a") as f:
        f.write(fragment)


def test_read_log_skips_a_torn_last_line_and_reports_it(tmp_path, rig):
    s = _session(tmp_path, rig)
    s.log("a")
    _torn(s)
    records = s.read_log()
    assert [r["event"] for r in records] == ["session_created", "a", "log_torn_line"]
    assert (records[-1]["line"], records[-1]["bytes"], records[-1]["level"]) == (3, len(TORN), "warning")


def test_log_after_a_torn_line_finishes_it_instead_of_gluing_onto_it(tmp_path, rig):
    s = _session(tmp_path, rig)
    _torn(s)
    s.log("b", lamp=3)
    lines = (s.path / "log.jsonl").read_text().splitlines()
    assert lines[1] == TORN and json.loads(lines[2])["event"] == "log_torn_line"
    assert json.loads(lines[3])["event"] == "b"


def test_read_log_after_a_finished_torn_line_skips_it_and_reads_on(tmp_path, rig):
    s = _session(tmp_path, rig)
    _torn(s)
    s.log("b", lamp=3)
    s.log("c")
    records = s.read_log()
    assert [r["event"] for r in records] == ["session_created", "log_torn_line", "b", "c"]
    assert records[1]["line"] == 2 and records[2]["lamp"] == 3


def test_read_log_of_a_line_torn_inside_a_utf8_character_reports_it(tmp_path, rig):
    s = _session(tmp_path, rig)
    with open(s.path / "log.jsonl", "ab") as f:
        f.write('{"t": "2025-01-01T00:00:00.000Z", "event": "x", "object": "caf\u00e9'.encode()[:-1])
    assert s.read_log()[-1]["event"] == "log_torn_line"


def test_an_unterminated_but_complete_last_line_is_read_and_finished_without_a_report(tmp_path, rig):
    s = _session(tmp_path, rig)
    _torn(s, '{"t": "2025-01-01T00:00:00.000Z", "event": "a"}')
    assert [r["event"] for r in s.read_log()] == ["session_created", "a"]
    s.log("b")
    assert [r["event"] for r in s.read_log()] == ["session_created", "a", "b"]


def test_a_bad_line_in_the_middle_of_the_log_is_an_error_naming_it(tmp_path, rig):
    s = _session(tmp_path, rig)
    with open(s.path / "log.jsonl", "a") as f:
        f.write(TORN + '{"t": "2025-01-01T00:00:00.000Z", "event": "glued"}\n')
    s.log("b")
    with pytest.raises(SessionError, match=r"log\.jsonl line 2 is not valid JSON$"):
        s.read_log()


def test_a_bad_last_line_that_is_terminated_is_an_error_not_a_torn_line(tmp_path, rig):
    s = _session(tmp_path, rig)
    _torn(s, TORN + "\n")
    with pytest.raises(SessionError, match=r"log\.jsonl line 2 is not valid JSON$"):
        s.read_log()


def test_writes_leave_no_temp_files(tmp_path, rig):
    s = _session(tmp_path, rig)
    s.set_plan([1])
    s.write_capture(1, _rgb())
    assert not [p for p in s.path.rglob(".*")]


def test_info_summarises_the_session(tmp_path, rig):
    s = _session(tmp_path, rig)
    s.set_plan([1, 2])
    s.write_capture(1, _rgb())
    info = s.info()
    assert info["object"] == "spot" and info["size"] == (ROWS, COLS)
    assert (info["planned"], info["captured"], info["missing"]) == ([1, 2], [1], [2])
    assert info["truth"] is False and info["results"] == []


def test_toml_writer_round_trips_through_tomllib():
    data = {"a": {"s": 'q"uo\\te\n\x7f é', "i": -3, "f": 1e-9, "n": float("inf"), "b": True,
                  "l": [1, 2], "e": [], "sub": {"x": 0.5}}, "odd key": {}}
    assert tomllib.loads(toml_dumps(data)) == data


def test_open_refuses_half_float_capture(tmp_path, rig):
    s = _session(tmp_path, rig)
    s.write_capture(2, _rgb())
    OpenEXR.File({}, {"RGB": _rgb().astype(np.float16)}).write(str(s.path / capture_file(2)))
    with pytest.raises(SessionError, match=r"captures/lamp_002\.exr channel R has type float16; expected float32"):
        Session.open(s.path)


def test_hand_written_session_following_the_doc_opens(tmp_path):
    d = tmp_path / "lab"
    (d / "captures").mkdir(parents=True)
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION}, {"r": _range()}).write(str(d / "range.exr"))
    OpenEXR.File({}, {"RGB": _rgb()}).write(str(d / "captures" / "lamp_003.exr"))
    sha = hashlib.sha256((d / "captures" / "lamp_003.exr").read_bytes()).hexdigest()
    (d / "session.toml").write_text(f"""
[session]
format_version = 1
object = "mug"
created = "2025-01-31T14:02:03Z"
software_version = "labtool 2.1"

[rig.scan]
n_rows = {ROWS}
n_cols = {COLS}

[plan]
lamps = [3, 40]

[captures]
lamp_003 = {{ file = "captures/lamp_003.exr", sha256 = "{sha}", captured = "2025-01-31T14:05:00Z" }}
""")
    s = Session.open(d, verify=True)
    assert s.captured_lamps() == [3] and s.pending_lamps() == [40]
    assert np.array_equal(s.read_capture(3), _rgb())


def test_held_out_lamps_given_at_creation_are_in_the_first_manifest(tmp_path, rig):
    Session.create(tmp_path / "s", rig, "spot", held_out=[29, 3])
    written = tomllib.loads((tmp_path / "s" / "session.toml").read_text())
    assert written["held_out"]["lamps"] == [29, 3]


def test_a_bad_held_out_lamp_at_creation_is_refused_before_anything_is_written(tmp_path, rig):
    with pytest.raises(SessionError, match="held_out.lamps"):
        Session.create(tmp_path / "s", rig, "spot", held_out=[rig.n_lamps])
    assert not (tmp_path / "s").exists()


def test_a_new_session_records_a_unique_id_operator_and_notes(tmp_path, rig):
    a = Session.create(tmp_path / "a", rig, "spot", operator="A. Tanaka", notes="glossy side up\nsecond try")
    b = Session.create(tmp_path / "b", rig, "spot")
    opened = Session.open(tmp_path / "a", require_range=False)
    assert re.fullmatch(r"[0-9a-f]{8}-[0-9a-f]{4}-4[0-9a-f]{3}-[89ab][0-9a-f]{3}-[0-9a-f]{12}", opened.id)
    assert opened.id == a.id != b.id
    assert (opened.operator, opened.notes) == ("A. Tanaka", "glossy side up\nsecond try")
    assert (b.operator, b.notes) == (None, "")


def test_a_session_written_before_ids_opens_without_one(tmp_path, rig):
    s = _session(tmp_path, rig)
    text = (s.path / "session.toml").read_text()
    (s.path / "session.toml").write_text(re.sub(r'^id = ".*"\n', "", text, flags=re.M))
    old = Session.open(s.path)
    assert old.id is None and old.info()["id"] is None and old.operator is None


def test_an_operator_spanning_lines_is_refused(tmp_path, rig):
    with pytest.raises(SessionError, match="operator must be a non-empty one-line string"):
        Session.create(tmp_path / "s", rig, "spot", operator="a\nb")


def test_a_recorded_operator_that_is_not_a_string_is_named(tmp_path, rig):
    s = _session(tmp_path, rig)
    _edit_manifest(s.path, 'object = "spot"', 'object = "spot"\noperator = 7')
    with pytest.raises(SessionError, match="session.operator = 7 is invalid"):
        Session.open(s.path)
