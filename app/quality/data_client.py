"""A Dask client that unpickles nothing a task or its worker sends back: results as msgpack data only.

A stock distributed.Client unpickles three things a worker sends: the result (with the default deserializers), the
result's *type* (in the scheduler's "key-in-memory" report, as soon as a task finishes, before the result is asked
for) and a failed task's exception and traceback (in "task-erred", as soon as it fails). Any of them can run code in
the client. DataOnlyClient deserializes results with msgpack only (a pickled result is refused), drops the reported
type and records a failed task's error as fixed text. Frames that the scheduler itself marks as pickled are still
unpickled by distributed's protocol layer: a scheduler is trusted as a whole (docs/reestimate.md).

Imported only where a cluster is asked for (it imports distributed).
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from typing import Any

import distributed

from app.quality.cluster_access import ClusterAccessError

# What results may be deserialized with: plain data (str, numbers, lists, dicts), never pickle.
DATA_SERIALIZERS = ("msgpack",)
# The error a failed task gets in place of its (pickled, never unpickled) exception.
TASK_ERRED = "the task failed on its worker (its exception was not unpickled; see the worker's log)"
# distributed logs each refused (pickled) result as CRITICAL with a traceback; the session's FAILED line says it.
PROTOCOL_LOGGER = "distributed.protocol.core"
# The scheduler reports that DataOnlyClient answers itself; a distributed version that routes them differently
# would bypass the guard, so the client refuses to run then.
GUARDED_REPORTS = ("key-in-memory", "task-erred")


class UnguardedClientError(ClusterAccessError):
    """The installed distributed no longer routes task reports through the handlers DataOnlyClient replaces."""


class DataOnlyClient(distributed.Client):
    """distributed.Client that takes results as msgpack data and unpickles no task type or task exception."""

    def __init__(self, address: str, **kwargs: Any) -> None:
        super().__init__(address, serializers=list(DATA_SERIALIZERS), deserializers=list(DATA_SERIALIZERS),
                         **kwargs)
        try:
            check_guarded(self)
        except UnguardedClientError:
            self.close()
            raise

    def _handle_key_in_memory(self, key: Any = None, type: Any = None, workers: Any = None) -> None:  # noqa: A002
        """A finished task: its pickled type is dropped, never unpickled."""
        super()._handle_key_in_memory(key=key, type=None, workers=workers)

    def _handle_task_erred(self, key: Any = None, exception: Any = None, traceback: Any = None) -> None:
        """A failed task: recorded with fixed text; its pickled exception and traceback are never unpickled."""
        super()._handle_task_erred(key=key, exception=TASK_ERRED, traceback=None)


def check_guarded(client: DataOnlyClient) -> None:
    """The client's report handlers are DataOnlyClient's own (else UnguardedClientError, naming the version)."""
    handlers = getattr(client, "_stream_handlers", {})
    own = {"key-in-memory": DataOnlyClient._handle_key_in_memory, "task-erred": DataOnlyClient._handle_task_erred}
    for op in GUARDED_REPORTS:
        if getattr(handlers.get(op), "__func__", None) is not own[op]:
            raise UnguardedClientError(f"distributed {distributed.__version__} routes {op!r} reports differently; "
                                       "refscan's guard against unpickling task data does not apply")


@contextlib.contextmanager
def refused_results_unlogged() -> Iterator[None]:
    """While inside, distributed's protocol logger stays silent (its level is restored afterwards): a refused result
    is reported as the session's FAILED line, not as a traceback on stderr."""
    logger = logging.getLogger(PROTOCOL_LOGGER)
    level = logger.level
    logger.setLevel(logging.CRITICAL + 1)
    try:
        yield
    finally:
        logger.setLevel(level)
