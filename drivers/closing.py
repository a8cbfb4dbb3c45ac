"""Leaving a `with` block of a device: close it, and never let a failing close hide the error already raised."""

from __future__ import annotations

import logging
from types import TracebackType
from typing import Self


class ClosesOnExit:
    """Mixin for a device with `device` (its name) and `close()`: `with` gives the device and closes it on every
    exit; when an error is already propagating, a close that fails too is logged rather than raised over it."""

    device: str

    def close(self) -> None:
        """Release the device (subclasses; idempotent)."""
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self.close()
            return
        try:
            self.close()
        except Exception as cleanup:  # never mask the error that is already propagating
            logging.getLogger(type(self).__module__).error("%s: close after %r failed: %s", self.device, exc, cleanup)
