"""Typed driver errors; every message names the device and the step that failed."""

from __future__ import annotations

from drivers.lamp_readback import LampReadback


class DeviceError(Exception):
    """Base of all driver errors: `device: step: detail`; `lamps` is the lamp bank's final read-back when the
    error left a connect or close that switched the lamps off and read them back (None otherwise)."""

    lamps: LampReadback | None = None

    def __init__(self, device: str, step: str, detail: str) -> None:
        self.device = device
        self.step = step
        self.detail = detail
        super().__init__(f"{device}: {step}: {detail}")


class DeviceTimeout(DeviceError):
    """The device did not answer (or finish) within the configured time."""


class ProtocolError(DeviceError):
    """A reply was garbled (bad checksum, bad framing) or made no sense."""

    def __init__(self, device: str, step: str, detail: str, code: int | None = None) -> None:
        self.code = code
        super().__init__(device, step, detail)


class DeviceFault(DeviceError):
    """The device answered with an error code (digitizer ERR, Modbus exception response)."""

    def __init__(self, device: str, step: str, code: int, detail: str) -> None:
        self.code = code
        super().__init__(device, step, f"error {code}: {detail}")


class DeviceBusy(DeviceFault):
    """The device refused a command because it is busy (the command was not accepted)."""


class Disconnected(DeviceError):
    """The link to the device is gone or could not be opened."""


class ReadbackMismatch(DeviceError):
    """Coils read back differ from what was written (stuck relay, foreign writer)."""

    def __init__(
        self, device: str, step: str, mismatches: list[tuple[int, int, int, bool, bool]]
    ) -> None:
        self.mismatches = mismatches
        self.lamp, self.unit, self.coil, self.expected, self.actual = mismatches[0]
        parts = [
            f"lamp {lamp} (unit {unit} coil {coil}) reads {'on' if act else 'off'},"
            f" expected {'on' if exp else 'off'}"
            for lamp, unit, coil, exp, act in mismatches
        ]
        super().__init__(device, step, "read-back mismatch: " + "; ".join(parts))


class LampsNotOff(DeviceError):
    """The final switch-off left lamps reading on, or the coils could not be read back at all."""

    def __init__(self, device: str, step: str, readback: LampReadback) -> None:
        super().__init__(device, step, readback.summary())
        self.lamps = readback


class ImageError(DeviceError):
    """The image the device reported in the drop folder is unreadable or truncated."""


class ConfigError(ValueError):
    """A configuration value is missing or invalid; the message names the key."""

    def __init__(self, key: str, detail: str) -> None:
        self.key = key
        super().__init__(f"config {key}: {detail}")
