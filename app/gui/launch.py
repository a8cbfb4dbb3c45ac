"""`refscan gui`: start the operator window, or render one view of it offscreen to a PNG (--screenshot)."""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

from PySide6.QtCore import QTimer
from PySide6.QtWidgets import QApplication

from app.gui.main_window import MainWindow


def has_display() -> bool:
    """True when a window can be shown (X11, Wayland, or a Qt platform chosen explicitly)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") or os.environ.get("QT_QPA_PLATFORM"))


def _application():
    """The QApplication (made once per process)."""
    return QApplication.instance() or QApplication([sys.argv[0] if sys.argv else "refscan"])


def wait_until_idle(window, timeout_s: float = 120.0) -> bool:
    """Process events until no task runs and, if a re-light scene is loaded, its first frame is shown."""
    app = _application()
    deadline = time.monotonic() + timeout_s
    c = window.controller
    while time.monotonic() < deadline:
        c.runner.wait(max(0.1, deadline - time.monotonic()))
        app.processEvents()
        if not c.runner.running() and (c.surface is None or window.views.relight.pane.image is not None):
            return True
        time.sleep(0.01)
    return False


def sweep_light(window, frames: int = 60) -> float | None:
    """Drag the re-light light across the image (as an operator would) and return the median frame time, ms."""
    app = _application()
    rv, render = window.views.relight, window.controller.render
    if window.controller.surface is None:
        return None
    render.times_ms.clear()
    for k in range(frames):
        rv.pane.dragged.emit(0.15 + 0.7 * k / max(frames - 1, 1), 0.45 + 0.25 * (k % 7) / 6)
        deadline = time.monotonic() + 2.0
        while len(render.times_ms) <= k and time.monotonic() < deadline:
            app.processEvents()
            time.sleep(0.001)
    app.processEvents()
    return render.median_ms()


def screenshot(path: str | Path, view: str, session: str | None, lab: str | None) -> int:
    """Open the session (connect to the lab when --lab is given), show one view, grab the window to a PNG."""
    if Path(path).suffix.lower() != ".png":
        raise ValueError(f"--screenshot {path}: the file must end in .png")
    app = _application()
    window = MainWindow(lab)
    window.show_view(view)
    window.show()
    if lab is not None:
        window.views.devices.connect_button.click()
        wait_until_idle(window)
    if session is not None:
        window.controller.open_session(session)
    ok = wait_until_idle(window)
    median = sweep_light(window) if view == "relight" else None
    app.processEvents()
    image = window.grab()
    error = window.views.messages.text if window.views.messages.kind == "error" else ""
    window.close()
    if not image.save(str(path)):
        raise OSError(f"--screenshot {path}: could not write the PNG")
    if error:
        print(f"refscan gui: the window shows an error: {error}", file=sys.stderr)
    if not ok:
        print(f"refscan gui: {path}: the window did not settle in time; the picture may be incomplete",
              file=sys.stderr)
    if median is not None:
        print(f"re-light: median frame {median:.2f} ms over {len(window.controller.render.times_ms)} positions of "
              "the light (render, tone map, image)")
    print(f"wrote {path} ({image.width()}x{image.height()}, view {view})")
    return 0 if ok and not error else 1


def run(session: str | None = None, lab: str | None = None, shot: str | None = None, view: str = "plan") -> int:
    """`refscan gui [SESSION] [--lab FILE] [--screenshot FILE.png --view NAME]`."""
    if shot is not None and not has_display():
        os.environ["QT_QPA_PLATFORM"] = "offscreen"
    if shot is None and not has_display():
        raise ValueError("no display (DISPLAY is not set): run it on a desktop, or render a view with "
                         "--screenshot FILE.png")
    if session is not None and not Path(session).is_dir():
        raise ValueError(f"session {session}: no such directory")
    if shot is not None:
        return screenshot(shot, view, session, lab)
    app = _application()
    window = MainWindow(lab)
    close_on_signals(window)
    window.show()
    if session is not None:
        window.views.session.open_edit.setText(session)
        window.controller.open_session(session)
    return app.exec()


def close_on_signals(window) -> None:
    """Ctrl-C, SIGTERM and SIGHUP close the window as its close button does (abort, all lamps off and read back, lab
    closed)."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, lambda *_: window.close())
    timer = QTimer(window)
    timer.timeout.connect(lambda: None)      # lets Python run its signal handlers while Qt waits
    timer.start(200)
