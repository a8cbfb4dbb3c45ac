"""The GUI in a real X window (Xvfb, the xcb platform), not offscreen: a whole session through its buttons."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from PySide6.QtGui import QImage

HERE = Path(__file__).resolve().parent
XVFB = shutil.which("Xvfb")
VIEWS = ("range", "plan", "capture", "estimate", "results", "relight")


@pytest.fixture
def x_display():
    """A fresh Xvfb server (1600x1000, 24 bit, no TCP); its display name, the server stopped afterwards."""
    proc = subprocess.Popen([XVFB, "-displayfd", "1", "-screen", "0", "1600x1000x24", "-nolisten", "tcp"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        number = proc.stdout.readline().strip()
        assert number.isdigit(), "Xvfb did not report its display"
        yield f":{number}"
    finally:
        proc.terminate()
        proc.wait(timeout=10)


@pytest.mark.skipif(XVFB is None, reason="needs Debian's xvfb (apt-get install xvfb libxcb-cursor0 libxcb-icccm4 "
                                         "libxcb-keysyms1; .ci/run installs them)")
def test_a_whole_session_runs_in_a_real_x_window_and_every_view_is_grabbed_from_it(x_display, tmp_path):
    env = {**os.environ, "DISPLAY": x_display, "QT_QPA_PLATFORM": "xcb", "REFSCAN_SCREENSHOTS": str(tmp_path)}
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-W",
                           "ignore::DeprecationWarning", str(HERE / "xwindow_session.py")], env=env,
                          capture_output=True, text=True, timeout=600, cwd=HERE.parents[2])
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-2000:]
    for view in VIEWS:
        img = QImage(str(tmp_path / f"gui-{view}.png"))
        small = img.scaled(200, 120)
        colours = {small.pixel(x, y) for x in range(small.width()) for y in range(small.height())}
        assert img.width() >= 1200 and len(colours) > 100, view            # plots and text, not a blank window
