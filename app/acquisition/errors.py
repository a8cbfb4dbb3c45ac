"""The app-level acquisition errors, and the one conversion of a device failure into them.

The lab's devices raise drivers.errors.DeviceError (device, step, detail); everything above app.acquisition
(the CLI, the GUI) sees only AcquisitionError, whose step says what the app was doing when the device failed.
"""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator

from drivers.errors import DeviceError
from drivers.lamp_readback import ALL_OFF, LampReadback

LAMPS_ALL_OFF = ALL_OFF  # what a read-back with every coil off says (LampReadback.summary), for the CLI and the GUI


class AcquisitionError(RuntimeError):
    """An acquisition step failed: `device: step: detail`; `lamps` is the final read-back of the lamp bank after
    the switch-off on the way out (None when no read-back was made)."""

    def __init__(self, device: str, step: str, detail: str, *, lamps: LampReadback | None = None) -> None:
        self.device, self.step, self.detail = device, step, detail
        self.lamps = lamps
        super().__init__(f"{device}: {step}: {detail}")


class AcquisitionAborted(AcquisitionError):
    """The cancel token (abort flag) was set; the lamps were switched off and read back (`lamps`); the session can
    be resumed."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C, SIGTERM or SIGHUP stopped the run: handled exactly like Ctrl-C (it is a KeyboardInterrupt); `lamps` is
    the final read-back of the lamp bank once the run has switched them off (None before that)."""

    def __init__(self, signum: int, lamps: LampReadback | None = None) -> None:
        self.signum, self.lamps = signum, lamps
        super().__init__(f"interrupted ({self.signal_name})")

    @property
    def signal_name(self) -> str:
        """SIGINT (Ctrl-C), SIGTERM, SIGHUP."""
        return signal.Signals(self.signum).name

    @property
    def exit_code(self) -> int:
        """128 + the signal number, as a shell reports a process ended by that signal (130 for Ctrl-C)."""
        return 128 + self.signum


def device_failure(exc: DeviceError, step: str) -> AcquisitionError:
    """The app-level error for a device failure during `step`: `device: step: device step: detail` (with the lamp
    read-back the driver made, if any)."""
    return AcquisitionError(exc.device, f"{step}: {exc.step}", exc.detail, lamps=exc.lamps)


@contextlib.contextmanager
def device_errors(step: str) -> Iterator[None]:
    """Run a block; a device failure in it leaves as AcquisitionError (device_failure) chained to it."""
    try:
        yield
    except DeviceError as exc:
        raise device_failure(exc, step) from exc
