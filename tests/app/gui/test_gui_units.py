"""The GUI's small pure helpers: checklist, time remaining, iteration curves, readable errors, tone mapping."""

from __future__ import annotations

import numpy as np
import pytest

from app.acquisition.errors import AcquisitionError, LampReadback
from app.gui.figures import iteration_series
from app.gui.imaging import auto_exposure, tone_map
from app.gui.loaders import log_text
from app.gui.steps import next_step, session_steps
from app.gui.views.capture_view import remaining_seconds
from app.gui.workers import Aborted, readable
from app.session.store import Session
from estimation.core.rig import RigConfig


def info(**kw):
    base = {"planned": [], "held_out": [], "captured": [], "results": [], "range": False, "size": (32, 32)}
    return {**base, **kw}


def test_a_resumed_session_shows_which_steps_are_done():
    steps = session_steps(info(range=True, planned=[3, 1, 2], captured=[1, 3]))
    assert [s.done for s in steps] == [True, True, False, False]
    assert steps[2].detail == "2 of 3 captured"
    assert next_step(steps) == "next: capture"


def test_a_finished_session_is_complete():
    steps = session_steps(info(range=True, planned=[1], captured=[1], results=["local"]))
    assert all(s.done for s in steps) and next_step(steps).startswith("session complete")


def test_time_remaining_counts_only_this_run_s_captures():
    assert remaining_seconds(10.0, k=7, n=12, k0=2, percent=0) == pytest.approx(10.0)   # 5 done in 10 s, 5 left
    assert remaining_seconds(1.0, k=2, n=12, k0=2, percent=0) is None


def test_iteration_records_with_any_key_names_give_a_curve():
    t, err, label = iteration_series([{"iteration": 0, "eq14_error": 2.0, "elapsed_s": 0.5},
                                      {"iteration": 1, "eq14_error": 1.0, "elapsed_s": 0.9}])
    assert t.tolist() == [0.5, 0.9] and err.tolist() == [2.0, 1.0] and label == "eq14_error"


def test_errors_read_as_one_line_naming_the_device():
    exc = AcquisitionError("digitizer (/dev/pts/3)", "texture scan", "error 50: SCAN hardware fault")
    assert readable(exc) == "digitizer (/dev/pts/3): texture scan: error 50: SCAN hardware fault"
    assert readable(KeyError("x")) == "KeyError: 'x'"
    assert readable(Aborted()) == "aborted by the operator"


def test_an_error_with_a_lamp_read_back_ends_with_what_it_found():
    on = AcquisitionError("lamp bank (tcp 127.0.0.1:502)", "capture lamp 5 (1 of 4): all off", "error 4",
                          lamps=LampReadback("lamp bank (tcp 127.0.0.1:502)", True, (5,)))
    off = AcquisitionError("digitizer (/dev/pts/3)", "texture scan", "error 50",
                           lamps=LampReadback("lamp bank (tcp 127.0.0.1:502)", True))
    assert readable(on).startswith("lamp bank (tcp 127.0.0.1:502): capture lamp 5 (1 of 4): all off: error 4; "
                                   "LAMPS STILL ON: lamp 5 read back on")
    assert readable(off) == "digitizer (/dev/pts/3): texture scan: error 50; all lamps read back off"


def test_tone_mapping_is_clipped_srgb_and_nan_is_black():
    rad = np.array([[[0.0, 0.5, np.nan], [2.0, 1.0, 0.25]]], np.float32)
    out = tone_map(rad, 1.0)
    assert out.dtype == np.uint8 and out[0, 0, 2] == 0 and out[0, 1, 0] == 255
    assert out[0, 0, 1] == round(0.5 ** (1 / 2.2) * 255)
    assert auto_exposure(np.full((4, 4, 3), 2.0)) == pytest.approx(0.45)


def test_a_torn_log_line_shows_in_the_session_log_as_a_warning(tmp_path):
    s = Session.create(tmp_path / "s", RigConfig(n_rows=8, n_cols=6), "spot")
    with open(s.path / "log.jsonl", "a") as f:
        f.write('{"t": "2026-12-18T16:00:00.000Z", "ev')
    text, fault = log_text(s.read_log()[-1])
    assert fault and "log torn line" in text and "line 2 was torn" in text


def test_a_log_record_reads_as_time_step_lamp_and_a_short_hash():
    record = {"t": "2026-12-18T16:31:30.714Z", "event": "capture_stored", "lamp": 17, "k": 3, "n": 12,
              "sha256": "eeb949941c05f2a5d0a9c1f1cfd1d6c95c8e6b1aa1e1f0f02c3e0a1b2c3d4e5f"}
    text, fault = log_text(record)
    assert text.split() == ["16:31:30", "capture", "lamp", "17", "(3", "of", "12)", "capture", "stored:", "sha256",
                            "eeb94994"]
    assert not fault


def test_log_times_read_in_seconds_and_long_lists_are_cut():
    text, _ = log_text({"t": "2026-12-18T16:31:30.714Z", "event": "lamp_off", "lamp": 3, "seconds": 0.07141,
                        "scan_s": 0.05371})
    assert "lamp off: in 0.0714 s, scan 0.0537 s" in text
    text, _ = log_text({"t": "2026-12-18T16:31:31.000Z", "event": "plan", "selected": list(range(20))})
    assert "plan" in text.split()[1] and "selected 0, 1, 2, 3, 4, 5, 6, 7 ... (12 more)" in text
