"""app/session/publish.py and Session.results_dir: results stay inside the session; readers never see a mix."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from app.session.publish import publish_results
from app.session.store import Session, SessionError
from estimation.core.rig import RigConfig

ROWS, COLS = 8, 6


@pytest.fixture
def session(tmp_path) -> Session:
    s = Session.create(tmp_path / "s", RigConfig().with_size(ROWS, COLS), "sphere")
    s.write_range(np.full((ROWS, COLS), 0.1, np.float32))
    return s


def maps(value: float) -> dict[str, np.ndarray]:
    return {"rho_d": np.full((ROWS, COLS, 3), value, np.float32), "rho_s": np.zeros((ROWS, COLS, 3), np.float32),
            "sigma": np.full((ROWS, COLS), 0.1, np.float32)}


def flags() -> np.ndarray:
    return np.ones((ROWS, COLS), np.uint32)


@pytest.fixture
def outside(tmp_path):
    folder = tmp_path / "elsewhere"
    folder.mkdir()
    (folder / "report.json").write_text("precious")
    (folder / "keep.txt").write_text("precious")
    return folder


def test_a_symlinked_method_folder_is_refused_and_its_target_untouched(session, outside):
    (session.path / "results").mkdir()
    (session.path / "results" / "local").symlink_to(outside)
    with pytest.raises(SessionError, match="results/local is a symbolic link"):
        publish_results(session, "local", maps(0.5), flags(), {"k": 1})
    assert sorted(p.name for p in outside.iterdir()) == ["keep.txt", "report.json"]
    assert (outside / "report.json").read_text() == "precious"


def test_a_symlinked_results_folder_is_refused(session, outside):
    (session.path / "results").symlink_to(outside)
    with pytest.raises(SessionError, match="results is a symbolic link"):
        publish_results(session, "photon", maps(0.5), flags(), {"k": 1})
    assert sorted(p.name for p in outside.iterdir()) == ["keep.txt", "report.json"]


def test_a_reader_during_rewrites_gets_one_complete_result_every_time(session):
    publish_results(session, "local", maps(0.0), flags(), {"k": 0})
    stop = threading.Event()

    def rewrite() -> None:
        k = 0
        while not stop.wait(0.02):          # a rewrite every 20 ms: far more often than any estimate publishes
            k += 1
            publish_results(session, "local", maps(float(k)), flags(), {"k": k})

    writer = threading.Thread(target=rewrite)
    writer.start()
    try:
        reader = Session.open(session.path)
        seen, deadline = set(), time.monotonic() + 60
        while len(seen) < 20 and time.monotonic() < deadline:                 # reads across 20 rewrites
            res = reader.read_results("local")
            assert float(res.params["rho_d"][0, 0, 0]) == res.report["k"]      # maps and report of one result
            seen.add(res.report["k"])
    finally:
        stop.set()
        writer.join()
    assert len(seen) >= 20


def test_missing_results_say_the_method_has_none(session):
    with pytest.raises(SessionError, match="report.json is missing"):
        session.read_results("local")
