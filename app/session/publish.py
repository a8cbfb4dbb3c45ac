"""Writing a method's results into a session so that no reader ever sees old and new files mixed.

A result is complete when both results/<method>/params.exr and report.json exist (docs/session-format.md).
The old report.json is moved aside first (to a hidden temp name that readers ignore), then params.exr and
the new report.json are written atomically, in that order: at every instant the method's result is the old
complete one, absent, or the new complete one. Other files of results/<method>/ (caches) are left alone.
"""

from __future__ import annotations

import contextlib
import os

import numpy as np

from app.session.atomic import temp_name
from app.session.store import PARAMS, REPORT, Session


def publish_results(session: Session, method: str, maps: dict[str, np.ndarray], flags: np.ndarray,
                    report: dict) -> None:
    """Replace results/<method>/ params.exr and report.json as one step for every reader."""
    folder = session.results_dir(method)
    old = folder / REPORT
    aside = None
    if old.is_file() and (folder / PARAMS).is_file():
        aside = temp_name(old)
        os.replace(old, aside)
    session.write_results(method, maps, flags, report)
    if aside is not None:
        with contextlib.suppress(FileNotFoundError):
            aside.unlink()
