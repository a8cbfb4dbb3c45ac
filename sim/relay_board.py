"""Simulated relay board: a real pymodbus server (TCP on loopback, or RTU on a pty) over a shared LampState."""

from __future__ import annotations

import asyncio
import functools
import ipaddress
import logging
import os
import select
import threading
import tty
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any

from pymodbus import FramerType
from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

log = logging.getLogger(__name__)


class BindRefused(ValueError):
    """The simulator would listen on a non-loopback address without explicit permission."""


def is_loopback(host: str) -> bool:
    """True for 'localhost' and loopback IP literals only."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_bind(host: str, allow_non_loopback: bool) -> None:
    """Refuse a non-loopback bind unless allowed explicitly."""
    if not allow_non_loopback and not is_loopback(host):
        raise BindRefused(
            f"refusing to bind the simulated relay board to {host!r}: not a loopback address "
            "(set allow_non_loopback = true in [sim] to allow it)"
        )


@dataclass
class Trigger:
    """When a fault fires: let `after` matching events pass, then fire `times` times (-1 = always, 0 = off)."""

    times: int = 0
    after: int = 0
    match: str = ""
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def fire(self, event: str = "") -> bool:
        """Count one event; True if the fault applies to it."""
        if self.match and event != self.match:
            return False
        with self._lock:
            if self.times == 0:
                return False
            if self.after > 0:
                self.after -= 1
                return False
            if self.times > 0:
                self.times -= 1
            return True

    @classmethod
    def from_table(cls, value: Any, key: str) -> Trigger:
        """Build from a TOML inline table {times, after, match}."""
        if not isinstance(value, Mapping) or not set(value) <= {"times", "after", "match"}:
            raise ValueError(f"{key}: expected a table with keys times, after, match")
        times, after, match = value.get("times", 0), value.get("after", 0), value.get("match", "")
        if not isinstance(times, int) or isinstance(times, bool) or times < -1:
            raise ValueError(f"{key}.times: expected an integer >= -1, got {times!r}")
        if not isinstance(after, int) or isinstance(after, bool) or after < 0:
            raise ValueError(f"{key}.after: expected an integer >= 0, got {after!r}")
        if not isinstance(match, str):
            raise ValueError(f"{key}.match: expected a string, got {match!r}")
        return cls(times=times, after=after, match=match)


class LampState:
    """Thread-safe relay states of every unit; the set of lamps on derives from them via the profile mapping."""

    def __init__(self, mapping: Sequence[tuple[int, int]], board_coils: int) -> None:
        self.mapping = tuple((int(u), int(c)) for u, c in mapping)
        self.board_coils = board_coils
        self._lamp_at = {where: lamp for lamp, where in enumerate(self.mapping)}
        self._coils = {unit: [False] * board_coils for unit in dict.fromkeys(u for u, _ in self.mapping)}
        self._lock = threading.Lock()

    @property
    def units(self) -> tuple[int, ...]:
        """Unit ids on the bus."""
        return tuple(self._coils)

    def lamp_at(self, unit: int, coil: int) -> int | None:
        """The lamp wired to a coil, if any."""
        return self._lamp_at.get((unit, coil))

    def lamps_on(self) -> frozenset[int]:
        """Lamps whose relay is closed right now."""
        with self._lock:
            return frozenset(lamp for lamp, (u, c) in enumerate(self.mapping) if self._coils[u][c])

    def is_on(self, lamp: int) -> bool:
        """One lamp's relay."""
        unit, coil = self.mapping[lamp]
        with self._lock:
            return self._coils[unit][coil]

    def coils(self, unit: int) -> list[bool]:
        """A copy of one unit's relay states."""
        with self._lock:
            return list(self._coils[unit])

    def write_coils(self, unit: int, address: int, values: Iterable[bool]) -> None:
        """Set consecutive relays of one unit."""
        values = [bool(v) for v in values]
        if address < 0 or address + len(values) > self.board_coils:
            raise IndexError(f"coils {address}..{address + len(values) - 1} outside 0..{self.board_coils - 1}")
        with self._lock:
            self._coils[unit][address : address + len(values)] = values

    def set_lamp(self, lamp: int, on: bool) -> None:
        """Set one lamp's relay directly (faults, tests)."""
        unit, coil = self.mapping[lamp]
        self.write_coils(unit, coil, [on])


class PtyLink:
    """Two raw ptys joined by a copying thread: a null-modem cable whose two ends are device paths."""

    def __init__(self) -> None:
        self._fds = [os.openpty(), os.openpty()]
        for _, slave in self._fds:
            tty.setraw(slave)
        self.ends = (os.ttyname(self._fds[0][1]), os.ttyname(self._fds[1][1]))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._copy, name="pty link", daemon=True)
        self._thread.start()

    def _copy(self) -> None:
        """Copy bytes master <-> master until stopped."""
        a, b = self._fds[0][0], self._fds[1][0]
        while not self._stop.is_set():
            ready, _, _ = select.select([a, b], [], [], 0.05)
            for fd in ready:
                try:
                    data = os.read(fd, 4096)
                    os.write(b if fd == a else a, data)
                except OSError:
                    continue

    def close(self) -> None:
        """Stop copying and release the ptys."""
        self._stop.set()
        self._thread.join(timeout=2)
        for master, slave in self._fds:
            for fd in (master, slave):
                try:
                    os.close(fd)
                except OSError:
                    pass


@dataclass
class RelayFaults:
    """Injectable relay-board faults; Trigger events are 'read' (FC 1) and 'write' (FC 5 / 15)."""

    exception: Trigger = field(default_factory=Trigger)
    exception_code: int = 4
    delay_reply: Trigger = field(default_factory=Trigger)
    delay_seconds: float = 1.0
    drop_reply: Trigger = field(default_factory=Trigger)
    drop_connection: Trigger = field(default_factory=Trigger)
    stuck_on: set[int] = field(default_factory=set)
    stuck_off: set[int] = field(default_factory=set)


class RelayBoard:
    """Modbus server holding the coils of every unit in a LampState (TCP by default, RTU on a PtyLink)."""

    def __init__(
        self,
        lamp_state: LampState,
        *,
        transport: str = "tcp",
        host: str = "127.0.0.1",
        port: int = 0,
        baudrate: int = 19200,
        faults: RelayFaults | None = None,
        allow_non_loopback: bool = False,
    ) -> None:
        if transport not in ("tcp", "rtu"):
            raise ValueError(f"transport must be 'tcp' or 'rtu', got {transport!r}")
        if transport == "tcp":
            check_bind(host, allow_non_loopback)
        self.lamp_state = lamp_state
        self.transport = transport
        self.faults = faults if faults is not None else RelayFaults()
        self.operations = 0
        self._host, self._port, self._baudrate = host, port, baudrate
        self._link: PtyLink | None = None
        self._server: ModbusTcpServer | ModbusSerialServer | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._drop_next = False
        for lamp in self.faults.stuck_on | self.faults.stuck_off:
            self.lamp_state.set_lamp(lamp, lamp in self.faults.stuck_on)

    # ------------------------------------------------------------------ API
    @property
    def address(self) -> tuple[str, int]:
        """(host, port) the TCP server listens on."""
        if self.transport != "tcp":
            raise AttributeError("an RTU relay board has no TCP address; use serial_port")
        return self._host, self._port

    @property
    def serial_port(self) -> str:
        """The pty path a Modbus RTU client opens."""
        if self._link is None:
            raise AttributeError("a TCP relay board has no serial port; use address")
        return self._link.ends[1]

    @property
    def endpoint(self) -> str:
        """Human-readable address."""
        return f"tcp {self._host}:{self._port}" if self.transport == "tcp" else f"rtu {self.serial_port}"

    def start(self) -> RelayBoard:
        """Start the server in its own asyncio thread; returns once it listens."""
        if self.transport == "rtu":
            self._link = PtyLink()
        self._loop = asyncio.new_event_loop()
        started: dict[str, BaseException | None] = {"error": None}
        ready = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(ready, started), name="relay board", daemon=True)
        self._thread.start()
        if not ready.wait(10) or started["error"] is not None:
            self.stop()
            raise RuntimeError(f"relay board did not start: {started['error']}")
        log.info("relay board listening on %s", self.endpoint)
        return self

    def stop(self) -> None:
        """Shut the server down and release the pty link (idempotent)."""
        loop, self._loop = self._loop, None
        if loop is not None and loop.is_running():
            if self._server is not None:
                try:
                    asyncio.run_coroutine_threadsafe(self._server.shutdown(), loop).result(5)
                except Exception as exc:  # pragma: no cover - shutdown is best effort
                    log.warning("relay board shutdown: %s", exc)
            loop.call_soon_threadsafe(loop.stop)
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        if loop is not None and not loop.is_running():
            loop.close()
        if self._link is not None:
            self._link.close()
            self._link = None
        self._server = None

    def stick(self, lamp: int, on: bool | None) -> None:
        """Weld a relay on (True) or off (False) from now on; None frees it."""
        self.faults.stuck_on.discard(lamp)
        self.faults.stuck_off.discard(lamp)
        if on is not None:
            (self.faults.stuck_on if on else self.faults.stuck_off).add(lamp)
            self.lamp_state.set_lamp(lamp, on)

    def __enter__(self) -> RelayBoard:
        return self.start() if self._loop is None else self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    # ------------------------------------------------------------- internals
    def _run(self, ready: threading.Event, started: dict[str, BaseException | None]) -> None:
        """Thread body: serve until the loop is stopped."""
        assert self._loop is not None
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._listen())
        except BaseException as exc:
            started["error"] = exc
            ready.set()
            return
        ready.set()
        self._loop.run_forever()

    async def _listen(self) -> None:
        """Create and start the pymodbus server."""
        devices = [self._device(unit) for unit in self.lamp_state.units]
        devices.append(self._device(0))  # catch-all for unknown unit ids
        if self.transport == "tcp":
            self._server = ModbusTcpServer(devices, address=(self._host, self._port), trace_packet=self._trace)
        else:
            assert self._link is not None
            self._server = ModbusSerialServer(
                devices, framer=FramerType.RTU, port=self._link.ends[0], baudrate=self._baudrate,
                trace_packet=self._trace,
            )
        await self._server.serve_forever(background=True)
        if self.transport == "tcp":
            self._port = self._server.transport.sockets[0].getsockname()[1]

    def _device(self, unit: int) -> SimDevice:
        """One unit's register map: `board_coils` coils (bit addressed) and token other tables."""
        n = self.lamp_state.board_coils
        return SimDevice(
            id=unit,
            action=functools.partial(self._action, unit),
            simdata=(
                [SimData(0, values=[False] * n, datatype=DataType.BITS)],
                [SimData(0, values=[False] * 16, datatype=DataType.BITS)],
                [SimData(0, values=[0], datatype=DataType.REGISTERS)],
                [SimData(0, values=[0], datatype=DataType.REGISTERS)],
            ),
        )

    async def _action(
        self, unit: int, fc: int, start: int, address: int, count: int, registers: list[int],
        values: list[bool] | list[int] | None,
    ) -> ExcCodes | None:
        """Every coil access: apply faults, then keep registers and LampState in step."""
        if unit == 0:  # a unit id nobody answers to
            if self.transport == "rtu":
                self._drop_next = True  # a real RS-485 bus stays silent
            return ExcCodes.GATEWAY_NO_RESPONSE
        self.operations += 1
        event = "read" if values is None else "write"
        f = self.faults
        if f.drop_connection.fire(event):
            log.warning("relay board fault: dropping the connection (%s unit %d)", event, unit)
            self._drop_connections()
            return None
        if f.delay_reply.fire(event):
            log.warning("relay board fault: delaying the reply by %.3g s", f.delay_seconds)
            await asyncio.sleep(f.delay_seconds)
        if f.drop_reply.fire(event):
            log.warning("relay board fault: dropping the reply (%s unit %d)", event, unit)
            self._drop_next = True
        if f.exception.fire(event):
            log.warning("relay board fault: exception %d (%s unit %d)", f.exception_code, event, unit)
            return ExcCodes(f.exception_code)
        if values is None:
            bits = self.lamp_state.coils(unit)  # registers pack 16 coils each, coil 16*r + i in bit i
            for r in range((len(bits) + 15) // 16):
                registers[r] = sum(1 << i for i, b in enumerate(bits[16 * r : 16 * r + 16]) if b)
            return None
        for i in range(len(values)):
            lamp = self.lamp_state.lamp_at(unit, address + i)
            if lamp in f.stuck_on:
                values[i] = True
            elif lamp in f.stuck_off:
                values[i] = False
        try:
            self.lamp_state.write_coils(unit, address, [bool(v) for v in values])
        except IndexError:
            return ExcCodes.ILLEGAL_ADDRESS
        return None

    def _drop_connections(self) -> None:
        """TCP: close every client connection; RTU: swallow this reply."""
        if self.transport == "rtu" or self._server is None:
            self._drop_next = True
            return
        for conn in list(self._server.active_connections.values()):
            conn.close()

    def _trace(self, sending: bool, data: bytes) -> bytes:
        """pymodbus packet hook: swallow a reply marked for dropping."""
        if sending and self._drop_next:
            self._drop_next = False
            return b""
        return data
