"""The one module that touches pymodbus: coil reads/writes over TCP or RTU, pymodbus outcomes as typed errors."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from types import MappingProxyType
from typing import Any

from pymodbus import FramerType
from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException

from drivers.config import LampBankConfig
from drivers.errors import DeviceBusy, DeviceFault, DeviceTimeout, Disconnected, ProtocolError

EXCEPTION_NAMES = MappingProxyType({
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value",
    4: "device failure",
    5: "acknowledge",
    6: "device busy",
    8: "memory parity error",
    10: "gateway path unavailable",
    11: "gateway target failed to respond",
})
BUSY_CODES = (5, 6)


class ModbusTransport:
    """Coil access on one Modbus bus; pymodbus retries are off (the caller decides what is safe to retry)."""

    def __init__(self, config: LampBankConfig, device: str) -> None:
        self.device = device
        self.endpoint = config.endpoint
        self._client: ModbusTcpClient | ModbusSerialClient
        if config.transport == "tcp":
            self._client = ModbusTcpClient(config.host, port=config.port, timeout=config.timeout, retries=0)
        else:
            self._client = ModbusSerialClient(
                config.serial_port,
                framer=FramerType.RTU,
                baudrate=config.baudrate,
                parity=config.parity,
                bytesize=config.bytesize,
                stopbits=config.stopbits,
                timeout=config.timeout,
                retries=0,
            )

    def connect(self, step: str) -> None:
        """Open the socket / serial port (Disconnected naming the endpoint if that fails)."""
        if not self._client.connect():
            raise Disconnected(self.device, step, f"cannot connect to {self.endpoint}")

    def close(self) -> None:
        """Close the link; the next request reconnects."""
        self._client.close()

    def read_coils(self, unit: int, address: int, count: int, step: str) -> list[bool]:
        """FC 1: `count` coils from `address` on `unit`."""
        rr = self._call(step, self._client.read_coils, address, count=count, device_id=unit)
        bits = getattr(rr, "bits", None)
        if bits is None or len(bits) < count or rr.function_code != 1:
            raise ProtocolError(self.device, step, f"unexpected reply to read coils on unit {unit}: {rr}")
        return [bool(b) for b in bits[:count]]

    def write_coil(self, unit: int, address: int, value: bool, step: str) -> None:
        """FC 5: one coil."""
        rr = self._call(step, self._client.write_coil, address, bool(value), device_id=unit)
        if rr.function_code != 5:
            raise ProtocolError(self.device, step, f"unexpected reply to write coil on unit {unit}: {rr}")

    def write_coils(self, unit: int, address: int, values: Sequence[bool], step: str) -> None:
        """FC 15: consecutive coils from `address`."""
        rr = self._call(step, self._client.write_coils, address, [bool(v) for v in values], device_id=unit)
        if rr.function_code != 15:
            raise ProtocolError(self.device, step, f"unexpected reply to write coils on unit {unit}: {rr}")

    def _call(self, step: str, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        """Run one request; map pymodbus outcomes to typed errors (a timeout drops the link to shed late replies)."""
        unit = kwargs.get("device_id")
        try:
            rr = fn(*args, **kwargs)
        except ConnectionException as exc:
            self._client.close()
            raise Disconnected(self.device, step, f"link to {self.endpoint} lost: {exc}") from exc
        except ModbusIOException as exc:
            self._client.close()
            detail = f"no valid reply from unit {unit} at {self.endpoint}: {exc}"
            raise DeviceTimeout(self.device, step, detail) from exc
        except ModbusException as exc:
            self._client.close()
            raise ProtocolError(self.device, step, f"unit {unit} at {self.endpoint}: {exc}") from exc
        except OSError as exc:
            self._client.close()
            raise Disconnected(self.device, step, f"link to {self.endpoint} lost: {exc}") from exc
        if rr.isError():
            code = int(getattr(rr, "exception_code", 0) or 0)
            name = EXCEPTION_NAMES.get(code, "unknown exception")
            detail = f"unit {unit} answered Modbus exception {code} ({name})"
            if code in BUSY_CODES:
                raise DeviceBusy(self.device, step, code, detail)
            raise DeviceFault(self.device, step, code, detail)
        return rr
