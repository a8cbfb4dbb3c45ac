"""Long work off the GUI thread: tasks on a QThreadPool that report progress, results and errors by signal."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from PySide6.QtCore import QCoreApplication, QEventLoop, QObject, QRunnable, QThreadPool, Signal, Slot

from app.acquisition.errors import AcquisitionError

log = logging.getLogger(__name__)

Report = Callable[[Any], None]
Work = Callable[[Report, threading.Event], Any]


class Aborted(Exception):
    """The operator aborted the task."""


def readable(exc: BaseException) -> str:
    """A one-line message for the operator: acquisition, value and OS errors as they are, others typed; an
    acquisition error that carries the final read-back of the lamps ends with what it found (LampReadback)."""
    text = " ".join(str(exc).split())
    if isinstance(exc, Aborted):
        return text or "aborted by the operator"
    if isinstance(exc, AcquisitionError) and exc.lamps is not None:
        return f"{text}; {exc.lamps.summary()}"
    if isinstance(exc, (AcquisitionError, ValueError, OSError)) and text:
        return text
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


@dataclass
class Callbacks:
    """What to call on the GUI thread when a task reports."""

    done: Callable[[Any], None] | None = None
    progress: Callable[[Any], None] | None = None
    failed: Callable[[str], None] | None = None
    finished: Callable[[], None] | None = None


class _Relay(QObject):
    """Lives on the GUI thread; signals emitted from the pool arrive here queued and call the callbacks.

    When a task ends the runner forgets it first, so a done or failed callback may start the next task.
    """

    progress = Signal(object)
    ended = Signal(bool, object)     # ok, result or message

    def __init__(self, callbacks: Callbacks, on_end: Callable[[], None]) -> None:
        super().__init__()
        self._cb, self._on_end = callbacks, on_end
        self.progress.connect(self._progress)
        self.ended.connect(self._ended)

    @Slot(object)
    def _progress(self, value: object) -> None:
        """A progress report from the task."""
        if self._cb.progress:
            self._cb.progress(value)

    @Slot(bool, object)
    def _ended(self, ok: bool, value: object) -> None:
        """The task ended: forget it, then call done or failed, then finished."""
        self._on_end()
        try:
            if ok and self._cb.done:
                self._cb.done(value)
            elif not ok and self._cb.failed:
                self._cb.failed(str(value))
        finally:
            if self._cb.finished:
                self._cb.finished()


class Task(QRunnable):
    """One unit of work: fn(report, abort) runs on a pool thread; its outcome goes back by signal."""

    def __init__(self, name: str, fn: Work, relay: _Relay) -> None:
        super().__init__()
        self.setAutoDelete(False)
        self.name, self.fn, self.relay = name, fn, relay
        self.abort = threading.Event()
        self.started = time.monotonic()
        self.ended = threading.Event()

    def run(self) -> None:
        """Run fn; every exception becomes a readable failure, never a crash."""
        try:
            result = self.fn(self.relay.progress.emit, self.abort)
        except BaseException as exc:  # the GUI must survive anything a task does
            if not isinstance(exc, (Aborted, AcquisitionError, ValueError, OSError)):
                log.exception("task %s failed", self.name)
            outcome: tuple[bool, object] = (False, f"{self.name}: {readable(exc)}")
        else:
            outcome = (True, result)
        self.ended.set()
        self.relay.ended.emit(*outcome)


@dataclass
class _Running:
    """A task in flight with its relay (kept alive until it ends)."""

    task: Task
    relay: _Relay
    exclusive: bool = field(default=False)


class TaskRunner(QObject):
    """Starts tasks, knows which run, aborts them and waits for them (processing events meanwhile)."""

    busy_changed = Signal(bool)

    def __init__(self, parent: QObject | None = None, threads: int = 4) -> None:
        super().__init__(parent)
        self.pool = QThreadPool(self)
        self.pool.setMaxThreadCount(threads)
        self._running: list[_Running] = []

    def start(self, name: str, fn: Work, callbacks: Callbacks | None = None, exclusive: bool = False) -> Task:
        """Run fn on the pool; an exclusive task refuses to start while another exclusive one runs."""
        if exclusive and self.exclusive_running():
            busy = ", ".join(r.task.name for r in self._running if r.exclusive)
            raise RuntimeError(f"{name}: wait until {busy} has finished (or abort it)")
        holder: list[_Running] = []
        relay = _Relay(callbacks or Callbacks(), lambda: self._ended(holder[0]))
        task = Task(name, fn, relay)
        holder.append(_Running(task, relay, exclusive))
        self._running.append(holder[0])
        self.busy_changed.emit(True)
        self.pool.start(task)
        return task

    def _ended(self, running: _Running) -> None:
        """Forget a finished task."""
        if running in self._running:
            self._running.remove(running)
        self.busy_changed.emit(bool(self._running))

    def running(self) -> list[str]:
        """Names of the tasks in flight."""
        return [r.task.name for r in self._running]

    def exclusive_running(self) -> bool:
        """True while an exclusive (device or estimation) task runs."""
        return any(r.exclusive for r in self._running)

    def abort_all(self) -> None:
        """Ask every running task to stop."""
        for r in self._running:
            r.task.abort.set()

    def wait(self, timeout_s: float = 30.0) -> bool:
        """Process events until no task runs (True) or the timeout passes (False)."""
        deadline = time.monotonic() + timeout_s
        app = QCoreApplication.instance()
        while self._running and time.monotonic() < deadline:
            if app is not None:
                app.processEvents(QEventLoop.ProcessEventsFlag.AllEvents, 20)
            time.sleep(0.005)
        return not self._running
