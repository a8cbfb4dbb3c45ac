"""What an estimation reports while it runs: typed events for the CLI, the report and the GUI, and one cancel token.

The pipeline hands each method adapter an `Emitter`; the adapter says which stage it is in (and, for an iterative
method, each iteration's error) and the emitter turns that into an `EstimationEvent` for the sink, after checking
the cancel token. Nothing downstream reads the message text to find a number.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum

from app.methods.prepared import PipelineError


class Stage(StrEnum):
    """Where the estimation (or `refscan report`) is."""

    GEOMETRY = "observation geometry"
    METHOD = "method"                        # a method starts
    FORM_FACTORS = "form factors"
    INTERREFLECTION = "interreflection"
    FORWARD = "forward model"
    INITIAL = "initial values"               # an iterative method runs the method it starts from
    TRACING = "photon tracing"
    ITERATION = "iteration"                  # one iteration of an iterative method: iteration and error are set
    REPORT = "report"                        # a stage of `refscan report` (the message says which)
    DONE = "done"


@dataclass(frozen=True)
class EstimationEvent:
    """One progress report of an estimation run (or of `refscan report`).

    message: the line for people (what `refscan estimate` prints). method: the method running, None outside one.
    fraction: share of the whole run done, in [0, 1], never decreasing within a run, 1.0 on the DONE event. It is
    an estimate: the run is cut into equal parts, the observation geometry and then each method in the order run;
    each method places its stages at fixed shares of its part, an iterative method spreads its iterations over
    its iteration share as k / its iteration limit, and a method run from inside another (method III's initial
    method) gets a sub-part of its caller's part. iteration, error: set on ITERATION events (error: the method's
    relative image error after that iteration, as in its report's 'iterations'). elapsed_s: seconds since the run
    started.
    """

    stage: Stage
    message: str
    fraction: float
    elapsed_s: float
    method: str | None = None
    iteration: int | None = None
    error: float | None = None

    @property
    def final(self) -> bool:
        """True for the last event of a run."""
        return self.stage == Stage.DONE


EstimationSink = Callable[[EstimationEvent], None]


def ignore(event: EstimationEvent) -> None:
    """An event sink that drops every event."""


class EstimationCancelled(PipelineError):
    """The cancel token was set: the run stopped, and the method it was in wrote nothing."""

    def __init__(self) -> None:
        super().__init__("estimation cancelled")


@dataclass
class _Run:
    """What every emitter of one run shares: the sink, the cancel token, the start time, the fraction so far."""

    sink: EstimationSink
    cancel: threading.Event | None
    clock: Callable[[], float]
    started: float
    fraction: float = 0.0


@dataclass(frozen=True)
class Emitter:
    """Sends a run's events: knows the method, the start time and which part [lo, hi] of the run it covers."""

    run: _Run = field(repr=False)
    method: str | None = None
    lo: float = 0.0
    hi: float = 1.0

    def check(self) -> None:
        """Raise EstimationCancelled when the cancel token is set."""
        if self.run.cancel is not None and self.run.cancel.is_set():
            raise EstimationCancelled()

    def part(self, lo: float, hi: float, method: str | None = None) -> Emitter:
        """The emitter of a share [lo, hi] of this one's part (of a method's, when method is given)."""
        span = self.hi - self.lo
        return Emitter(self.run, method or self.method, self.lo + span * lo, self.lo + span * hi)

    def emit(self, stage: Stage, message: str, *, at: float = 0.0, iteration: int | None = None,
             error: float | None = None) -> None:
        """Check the cancel token, then send an event `at` (0..1) of the way through this emitter's part."""
        self.check()
        share = min(1.0, max(0.0, at))
        self.run.fraction = max(self.run.fraction, min(1.0, self.lo + (self.hi - self.lo) * share))
        self._send(stage, message, iteration, error)

    def done(self, message: str) -> None:
        """The last event of the run (fraction 1.0), sent whatever the cancel token says: the run has finished."""
        self.run.fraction = 1.0
        self._send(Stage.DONE, message, None, None)

    def _send(self, stage: Stage, message: str, iteration: int | None, error: float | None) -> None:
        """Hand one event to the sink."""
        self.run.sink(EstimationEvent(stage, message, self.run.fraction, self.run.clock() - self.run.started,
                                      self.method, iteration, error))


def emitter(events: EstimationSink | None = None, cancel: threading.Event | None = None, *,
            clock: Callable[[], float] = time.perf_counter) -> Emitter:
    """The emitter of a new run starting now: events to `events` (none: dropped), stopped by `cancel`."""
    return Emitter(_Run(events or ignore, cancel, clock, clock()))


def silent() -> Emitter:
    """An emitter that sends nothing and is never cancelled (for timed samples and forward models)."""
    return emitter()
