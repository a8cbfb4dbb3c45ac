"""A cluster task's answer counts only as a valid JSON summary for its session and batch, with results on disk
rewritten after submission and matching what it reports."""

import hashlib
import json
import os

import pytest

from app.quality.reestimate_check import SummaryError, parse_summary, report_path, snapshot, written_by_batch

SESSION, BATCH = "/lab/s1", "b1"


def summary(**over):
    data = {"session": SESSION, "batch": BATCH, "ok": True, "seconds": 1.5,
            "methods": {"local": {"wall_s": 1.0, "relative_rmse": 0.1, "image_mean": None,
                                  "report_sha256": "a" * 64}}}
    data.update(over)
    return data


def test_a_valid_summary_is_accepted():
    assert parse_summary(json.dumps(summary()), SESSION, ["local"], BATCH) == summary()


def test_a_failed_summary_with_its_error_is_accepted():
    text = json.dumps({"session": SESSION, "batch": BATCH, "ok": False, "seconds": None, "error": "E: x"})
    assert parse_summary(text, SESSION, ["local"], BATCH)["error"] == "E: x"


@pytest.mark.parametrize("answer, says", [
    (b"{}", "not JSON text"),
    ("{", "not valid JSON"),
    ("[]", "not a JSON object"),
    (json.dumps(summary(batch="other")), "another session or batch"),
    (json.dumps(summary(session="/lab/s2")), "another session or batch"),
    (json.dumps(summary(ok="yes")), "'ok' is not true or false"),
    (json.dumps(summary(extra=1)), "has unknown 'extra'"),
    (json.dumps(summary(methods={})), "does not list exactly local"),
    (json.dumps(summary(methods={"local": {"wall_s": 1.0}})), "lacks 'relative_rmse'"),
    (json.dumps(summary(methods={"local": {"wall_s": "1", "relative_rmse": None, "image_mean": None,
                                           "report_sha256": "a" * 64}})), "wall_s is not a number"),
    (json.dumps(summary(methods={"local": {"wall_s": 1, "relative_rmse": None, "image_mean": None,
                                           "report_sha256": "x"}})), "report_sha256 is not a sha256"),
])
def test_an_answer_that_is_not_a_valid_summary_says_why(answer, says):
    with pytest.raises(SummaryError, match=says):
        parse_summary(answer, SESSION, ["local"], BATCH)


def write_report(session, text):
    """Publish report.json (and a params.exr beside it) as publish_results does: a new file renamed into place."""
    path = report_path(session, "local")
    path.parent.mkdir(parents=True, exist_ok=True)
    (path.parent / "params.exr").write_bytes(b"exr")
    tmp = path.with_name(".report.json.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return hashlib.sha256(text.encode()).hexdigest()


def ok_for(sha):
    return summary(methods={"local": {"wall_s": 1.0, "relative_rmse": None, "image_mean": None,
                                      "report_sha256": sha}})


def test_results_rewritten_after_submission_and_matching_the_summary_pass(tmp_path):
    write_report(tmp_path, '{"old": 1}')
    before = snapshot(str(tmp_path), ["local"])
    sha = write_report(tmp_path, '{"new": 2}')
    assert written_by_batch(str(tmp_path), ok_for(sha), before) is None


def test_results_unchanged_since_submission_are_not_written_by_this_batch(tmp_path):
    sha = write_report(tmp_path, '{"old": 1}')
    before = snapshot(str(tmp_path), ["local"])
    assert "was not rewritten by this batch" in written_by_batch(str(tmp_path), ok_for(sha), before)


def test_results_other_than_the_task_reports_fail(tmp_path):
    before = snapshot(str(tmp_path), ["local"])
    write_report(tmp_path, '{"new": 2}')
    assert "sha256 differs" in written_by_batch(str(tmp_path), ok_for("0" * 64), before)


def test_missing_results_fail(tmp_path):
    before = snapshot(str(tmp_path), ["local"])
    assert "does not exist" in written_by_batch(str(tmp_path), ok_for("0" * 64), before)
