"""What an acquisition reports while it runs: a small typed event stream for the CLI bar and the GUI."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum


class Stage(StrEnum):
    """Where the acquisition is."""

    CONNECT = "connect"
    RANGE = "range"
    PLAN = "plan"
    CAPTURE = "capture"
    DONE = "done"
    ABORTED = "aborted"
    FAILED = "failed"


@dataclass(frozen=True)
class AcquisitionEvent:
    """One progress report: stage, lamp, k of n captures finished, scan percent, seconds since start."""

    stage: Stage
    message: str
    k: int = 0
    n: int = 0
    lamp: int | None = None
    percent: int | None = None
    seconds: float = 0.0

    @property
    def final(self) -> bool:
        """True for the last event of an acquisition (done, aborted or failed)."""
        return self.stage in (Stage.DONE, Stage.ABORTED, Stage.FAILED)


EventSink = Callable[[AcquisitionEvent], None]


def ignore(event: AcquisitionEvent) -> None:
    """An event sink that drops every event."""
