"""A small progress bar on stderr for long work (the GUI shows the same events its own way)."""

from __future__ import annotations

import sys
import time
from typing import TextIO

from app.methods.events import EstimationEvent, EstimationSink


class ProgressBar:
    """`with ProgressBar(total, label) as bar: bar.update(k, note)` draws a bar with the time remaining."""

    def __init__(self, total: int, label: str, stream: TextIO | None = None, width: int = 28) -> None:
        self.total, self.label, self.width = max(1, total), label, width
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.start = time.perf_counter()
        self.done = 0

    def __enter__(self) -> ProgressBar:
        self.update(0)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()

    def update(self, done: int, note: str = "") -> None:
        """Show `done` of `total` finished, with an optional note."""
        self.done = done
        frac = min(1.0, done / self.total)
        elapsed = time.perf_counter() - self.start
        eta = elapsed / frac - elapsed if frac > 0 else float("nan")
        bar = "#" * int(round(frac * self.width))
        eta_s = f"{eta:5.1f}s left" if frac > 0 and done < self.total else f"{elapsed:5.1f}s"
        line = f"{self.label} [{bar:<{self.width}}] {done}/{self.total} {eta_s} {note}".rstrip()
        if self.tty:
            self.stream.write("\r\033[K" + line)
        elif done in (0, self.total) or note:
            self.stream.write(line + "\n")
        self.stream.flush()


def event_lines(prefix: str, stream: TextIO | None = None) -> EstimationSink:
    """An estimation event sink that writes each event's message as one line, `prefix: message` (stderr)."""
    def show(event: EstimationEvent) -> None:
        print(f"{prefix}: {event.message}", file=stream if stream is not None else sys.stderr, flush=True)
    return show
