"""The app-level acquisition errors, and the one conversion of a device failure into them.

The lab's devices raise drivers.errors.DeviceError (device, step, detail); everything above app.acquisition
(the CLI, the GUI) sees only AcquisitionError, whose step says what the app was doing when the device failed.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from drivers.errors import DeviceError


class AcquisitionError(RuntimeError):
    """An acquisition step failed: `device: step: detail`, with every lamp switched off."""

    def __init__(self, device: str, step: str, detail: str) -> None:
        self.device, self.step, self.detail = device, step, detail
        super().__init__(f"{device}: {step}: {detail}")


class AcquisitionAborted(AcquisitionError):
    """The cancel token (abort flag) was set; lamps are off and the session can be resumed."""


def device_failure(exc: DeviceError, step: str) -> AcquisitionError:
    """The app-level error for a device failure during `step`: `device: step: device step: detail`."""
    return AcquisitionError(exc.device, f"{step}: {exc.step}", exc.detail)


@contextlib.contextmanager
def device_errors(step: str) -> Iterator[None]:
    """Run a block; a device failure in it leaves as AcquisitionError (device_failure) chained to it."""
    try:
        yield
    except DeviceError as exc:
        raise device_failure(exc, step) from exc
