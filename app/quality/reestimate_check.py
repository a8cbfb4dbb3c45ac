"""What a re-estimation task sends back, checked as data: its JSON summary's schema, then the session on disk.

A task's answer is JSON text only. Before it counts as "ok", the summary must name the session and the batch it was
sent, carry exactly the fields below, and each method's results/<method>/report.json must have been rewritten
since the batch was submitted (a different file or different content than the snapshot taken before submission)
and be the very file the task reports (same sha256), with its params.exr beside it. A worker that only claims
success, or answers with anything that is not such a summary, makes the session FAILED with the reason.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

from app.session.store import PARAMS, REPORT, RESULTS_DIR

# A summary is a few hundred bytes per method; anything far larger is not one (and is not parsed).
MAX_SUMMARY_CHARS = 1_000_000
OK_KEYS = ("session", "batch", "ok", "seconds", "methods")
FAILED_KEYS = ("session", "batch", "ok", "seconds", "error")
METHOD_KEYS = ("wall_s", "relative_rmse", "image_mean", "report_sha256")
SHA256 = re.compile(r"[0-9a-f]{64}")


class SummaryError(ValueError):
    """A task's answer is not a valid summary for the session and batch it was sent; one line."""


class Fingerprint(NamedTuple):
    """Which file a report.json is (inode, modification time) and what it holds (sha256)."""

    inode: int
    mtime_ns: int
    sha256: str


def report_path(session: str | Path, method: str) -> Path:
    """results/<method>/report.json of a session."""
    return Path(session) / RESULTS_DIR / method / REPORT


def fingerprint(path: Path) -> Fingerprint | None:
    """The file's fingerprint, None when it does not exist."""
    try:
        st = path.stat()
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    return Fingerprint(st.st_ino, st.st_mtime_ns, hashlib.sha256(data).hexdigest())


def snapshot(session: str, methods: Sequence[str]) -> dict[str, Fingerprint | None]:
    """Each method's report.json fingerprint before the batch is submitted."""
    return {m: fingerprint(report_path(session, m)) for m in methods}


def parse_summary(text: object, session: str, methods: Sequence[str], batch: str) -> dict:
    """The summary in a task's answer, its schema checked (else SummaryError saying what is wrong)."""
    if not isinstance(text, str):
        raise SummaryError(f"the answer is {type(text).__name__}, not JSON text")
    if len(text) > MAX_SUMMARY_CHARS:
        raise SummaryError(f"the answer is {len(text)} characters, more than a summary ({MAX_SUMMARY_CHARS})")
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise SummaryError(f"the answer is not valid JSON ({' '.join(str(exc).split())})") from None
    if not isinstance(data, dict):
        raise SummaryError("the answer is not a JSON object")
    if data.get("session") != session or data.get("batch") != batch:
        raise SummaryError("the answer is for another session or batch")
    if not isinstance(data.get("ok"), bool):
        raise SummaryError("'ok' is not true or false")
    _keys(data, OK_KEYS if data["ok"] else FAILED_KEYS, "the summary")
    if data["seconds"] is not None and not _number(data["seconds"]):
        raise SummaryError("'seconds' is not a number")
    if not data["ok"]:
        if not isinstance(data["error"], str):
            raise SummaryError("'error' is not a string")
        return data
    per = data["methods"]
    if not isinstance(per, dict) or list(per) != list(methods):
        raise SummaryError(f"'methods' does not list exactly {', '.join(methods)}")
    for m, v in per.items():
        _method_entry(m, v)
    return data


def _method_entry(method: str, value: Any) -> None:
    """One method's entry: its wall time, its image errors (or null) and its report's sha256."""
    if not isinstance(value, dict):
        raise SummaryError(f"methods.{method} is not an object")
    _keys(value, METHOD_KEYS, f"methods.{method}")
    if not _number(value["wall_s"]):
        raise SummaryError(f"methods.{method}.wall_s is not a number")
    for key in ("relative_rmse", "image_mean"):
        if value[key] is not None and not _number(value[key]):
            raise SummaryError(f"methods.{method}.{key} is not a number or null")
    if not isinstance(value["report_sha256"], str) or not SHA256.fullmatch(value["report_sha256"]):
        raise SummaryError(f"methods.{method}.report_sha256 is not a sha256")


def _keys(value: Mapping, expected: Sequence[str], where: str) -> None:
    """Exactly these keys (else SummaryError naming the first missing or extra one)."""
    missing = [k for k in expected if k not in value]
    extra = [k for k in value if k not in expected]
    if missing or extra:
        raise SummaryError(f"{where} {'lacks ' + repr(missing[0]) if missing else 'has unknown ' + repr(extra[0])}")


def _number(value: Any) -> bool:
    """A JSON number (not a boolean); NaN is one (an undefined error is recorded as NaN)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def written_by_batch(session: str, summary: dict, before: Mapping[str, Fingerprint | None]) -> str | None:
    """None when every method's results on disk were rewritten after submission and are the ones the task reports;
    else what is wrong, in one line."""
    for method, entry in summary["methods"].items():
        path = report_path(session, method)
        now = fingerprint(path)
        where = f"{RESULTS_DIR}/{method}/{REPORT}"
        if now is None:
            return f"{where} does not exist after the task reported it written"
        if not (path.parent / PARAMS).is_file():
            return f"{RESULTS_DIR}/{method}/{PARAMS} does not exist after the task reported it written"
        old = before.get(method)
        if old is not None and (now.inode, now.sha256) == (old.inode, old.sha256):
            return f"{where} was not rewritten by this batch (the same file as before it was submitted)"
        if now.sha256 != entry["report_sha256"]:
            return f"{where} is not the report the task says it wrote (sha256 differs)"
    return None
