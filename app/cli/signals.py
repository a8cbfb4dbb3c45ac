"""Ctrl-C, SIGTERM and SIGHUP as one thing for a command that drives the lab: app.acquisition.errors.Interrupted.

Inside `interrupts()` each of the three signals raises Interrupted(signum) in the main thread, so a SIGTERM from a
service manager or a SIGHUP from a closed terminal takes the very path Ctrl-C takes (abort, every lamp off and read
back, the log line, the message, exit 128 + signum). A second signal while that clean-up runs is reported and
ignored, so it cannot cut the switch-off short; kill -9 still ends the process at once.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Iterator
from types import FrameType

from app.acquisition.errors import Interrupted

SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class _Gate:
    """Raises Interrupted on the first signal, ignores (and reports) the later ones."""

    def __init__(self) -> None:
        self.first: int | None = None

    def __call__(self, signum: int, frame: FrameType | None) -> None:
        """The signal handler."""
        if self.first is None:
            self.first = signum
            raise Interrupted(signum)
        print(f"refscan: {signal.Signals(signum).name} ignored: still switching the lamps off after "
              f"{signal.Signals(self.first).name}", file=sys.stderr, flush=True)


@contextlib.contextmanager
def interrupts() -> Iterator[None]:
    """SIGINT, SIGTERM and SIGHUP raise Interrupted for the duration (main thread only; elsewhere a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    gate = _Gate()
    previous = {sig: signal.signal(sig, gate) for sig in SIGNALS}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
