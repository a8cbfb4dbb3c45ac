"""The 60-lamp relay bank on Modbus: verified switching, all-off on every exit path, an on-time watchdog."""

from __future__ import annotations

import atexit
import functools
import logging
import threading
import time
import weakref
from collections.abc import Callable, Iterable
from typing import Any

from drivers.closing import ClosesOnExit
from drivers.config import LampBankConfig
from drivers.errors import (
    ConfigError,
    DeviceBusy,
    DeviceError,
    DeviceTimeout,
    Disconnected,
    LampsNotOff,
    ProtocolError,
    ReadbackMismatch,
)
from drivers.lamp_readback import LampReadback
from drivers.modbus_transport import ModbusTransport

log = logging.getLogger(__name__)
RETRYABLE = (DeviceTimeout, Disconnected, DeviceBusy, ProtocolError)  # coil reads/writes are idempotent
LINK_LOST = (DeviceTimeout, Disconnected, ProtocolError)  # the final switch-off tries one fresh connection after these
LOCK_WAIT = 10.0  # s the final switch-off waits for the bus lock (a request in flight ends within its timeout)


class LampBank(ClosesOnExit):
    """One coil per lamp through a relay-board profile; every switch is read back."""

    def __init__(self, config: LampBankConfig, transport: ModbusTransport | None = None) -> None:
        self.config = config
        self.profile = config.profile
        self.device = f"{config.name} ({config.endpoint})"
        self.n_lamps = config.n_lamps
        self.watchdog_trips: list[int] = []
        self._transport = transport if transport is not None else ModbusTransport(config, self.device)
        self._units = {unit: self.profile.lamps_of(unit) for unit in self.profile.units}
        self._lock = threading.RLock()
        self._commanded = [False] * self.n_lamps
        self._on_since: dict[int, float] = {}
        self._last_frame = float("-inf")
        self._connected = False
        self.readback: LampReadback | None = None  # the last final switch-off's read-back (shut_off)
        self._stop = threading.Event()
        self._watchdog: threading.Thread | None = None
        self._atexit = functools.partial(_all_off_at_exit, weakref.ref(self))
        atexit.register(self._atexit)

    def __enter__(self) -> LampBank:
        if not self._connected:
            self.connect()
        return self

    # ------------------------------------------------------------------ API
    @property
    def connected(self) -> bool:
        """Whether connect() succeeded and close() has not run."""
        return self._connected

    def connect(self) -> LampBank:
        """Open the bus, switch every lamp off (verified) and start the watchdog."""
        if self.config.transport == "tcp" and self.config.port == 0:
            raise ConfigError("lamp_bank.port", "0 only means 'let the simulator pick'; pass the lab's real port")
        with self._lock:
            try:
                self._transport.connect("connect")
                self._connected = True
                self._switch("connect: all off", [False] * self.n_lamps)
            except BaseException as exc:
                readback = self.shut_off()
                if isinstance(exc, DeviceError):
                    exc.lamps = readback
                self._transport.close()
                self._connected = False
                raise
        self._start_watchdog()
        return self

    def set_only(self, lamps: Iterable[int]) -> None:
        """Exactly these lamps on, all others off, verified by read-back."""
        wanted = self._check_lamps(lamps)
        self._switch(f"set only lamps {sorted(wanted)}", [lamp in wanted for lamp in range(self.n_lamps)])

    def on(self, lamp: int) -> None:
        """Switch one lamp on (others unchanged), verified."""
        self._single(lamp, True)

    def off(self, lamp: int) -> None:
        """Switch one lamp off (others unchanged), verified."""
        self._single(lamp, False)

    def all_off(self) -> None:
        """Switch every lamp off, verified."""
        self._switch("all off", [False] * self.n_lamps)

    def read_states(self) -> list[bool]:
        """What the board reports for each lamp (index = lamp)."""
        step = "read states"
        with self._lock:
            self._require_connected(step)
            try:
                states = [False] * self.n_lamps
                for unit in self._units:
                    for lamp, on in self._read_unit(unit, step):
                        states[lamp] = on
                return states
            except BaseException as exc:
                self._best_effort_off(step, exc)
                raise

    def shut_off(self) -> LampReadback:
        """The final switch-off: every coil written off, then every coil read back, whatever state the link is in
        (one fresh connection if it dropped or never came up). Never raises: the LampReadback says what was read,
        or why nothing could be; it is also kept as `readback`."""
        if not self._lock.acquire(timeout=LOCK_WAIT):
            readback = LampReadback.unknown(self.device, f"the bus stayed busy for {LOCK_WAIT:.0f} s")
        else:
            try:
                readback = self._off_and_read_back()
            finally:
                self._lock.release()
        self.readback = readback
        if readback.all_off:
            log.info("%s: final switch-off: %s", self.device, readback.summary())
        else:
            log.error("%s: final switch-off: %s", self.device, readback.summary())
        return readback

    def close(self) -> None:
        """Switch every lamp off and read them back (shut_off), stop the watchdog and close the bus; LampsNotOff
        (carrying the read-back) if a lamp still reads on or the coils could not be read."""
        self._stop_watchdog()
        with self._lock:
            if not self._connected:   # never connected, or closed: only the link a shut_off may have opened
                self._transport.close()
                atexit.unregister(self._atexit)
                return
            try:
                readback = self.shut_off()
            finally:
                self._transport.close()
                self._connected = False
                atexit.unregister(self._atexit)
        if not readback.all_off:
            raise LampsNotOff(self.device, "close", readback)

    # ------------------------------------------------------------ switching
    def _check_lamps(self, lamps: Iterable[int]) -> set[int]:
        """Validate lamp indexes."""
        wanted = set()
        for lamp in lamps:
            if isinstance(lamp, bool) or not isinstance(lamp, int) or not 0 <= lamp < self.n_lamps:
                raise ValueError(f"{self.device}: lamp must be an int in 0..{self.n_lamps - 1}, got {lamp!r}")
            wanted.add(lamp)
        return wanted

    def _single(self, lamp: int, value: bool) -> None:
        """FC 5 on one lamp's coil, then read back its unit."""
        self._check_lamps([lamp])
        desired = list(self._commanded)
        desired[lamp] = value
        self._switch(f"switch {'on' if value else 'off'} lamp {lamp}", desired, single=lamp)

    def _switch(self, step: str, desired: list[bool], single: int | None = None) -> None:
        """Write the desired states (FC 5 for one lamp, FC 15 per coil run otherwise) and verify them."""
        with self._lock:
            self._require_connected(step)
            try:
                if single is not None:
                    unit, coil = self.profile.mapping[single]
                    self._bus(step, self._transport.write_coil, unit, coil, desired[single])
                    touched = [unit]
                else:
                    # units that only switch lamps off go first, so two lamps are never lit needlessly
                    touched = sorted(self._units, key=lambda u: any(desired[lamp] for lamp, _ in self._units[u]))
                    for unit in touched:
                        for start, lamps in self._runs(unit):
                            self._bus(step, self._transport.write_coils, unit, start, [desired[lp] for lp in lamps])
                self._set_commanded(desired)
                self._verify(step, touched)
            except BaseException as exc:
                self._best_effort_off(step, exc)
                raise

    def _verify(self, step: str, units: Iterable[int]) -> None:
        """Read the units back and compare every mapped coil with what was commanded."""
        mismatches = []
        for unit in units:
            coils = dict(self._units[unit])
            for lamp, on in self._read_unit(unit, f"{step}: read back"):
                if on != self._commanded[lamp]:
                    mismatches.append((lamp, unit, coils[lamp], self._commanded[lamp], on))
        if mismatches:
            raise ReadbackMismatch(self.device, step, mismatches)

    def _read_unit(self, unit: int, step: str) -> list[tuple[int, bool]]:
        """(lamp, state) for every lamp on one unit, in one FC 1 request."""
        pairs = self._units[unit]
        first, last = pairs[0][1], pairs[-1][1]
        bits = self._bus(step, self._transport.read_coils, unit, first, last - first + 1)
        return [(lamp, bits[coil - first]) for lamp, coil in pairs]

    def _runs(self, unit: int) -> list[tuple[int, list[int]]]:
        """Consecutive-coil runs of one unit as (first coil, lamps)."""
        runs: list[tuple[int, list[int]]] = []
        previous = None
        for lamp, coil in self._units[unit]:
            if previous is not None and coil == previous + 1:
                runs[-1][1].append(lamp)
            else:
                runs.append((coil, [lamp]))
            previous = coil
        return runs

    def _bus(self, step: str, fn: Callable[..., Any], *args: Any) -> Any:
        """One paced request, retried within the budget (all coil requests are idempotent)."""
        retries = self.config.retries
        for attempt in range(retries + 1):
            self._pace()
            try:
                return fn(*args, step=step)
            except RETRYABLE as exc:
                if attempt == retries:
                    raise
                log.warning("%s: %s: %s; retry %d/%d", self.device, step, exc.detail, attempt + 1, retries)
            finally:
                self._last_frame = time.monotonic()

    def _pace(self) -> None:
        """Keep the inter-frame delay on the shared bus."""
        wait = self._last_frame + self.config.inter_frame_delay - time.monotonic()
        if wait > 0:
            time.sleep(wait)

    def _set_commanded(self, desired: list[bool]) -> None:
        """Record the commanded states and when each lamp came on."""
        now = time.monotonic()
        for lamp, on in enumerate(desired):
            if on and not self._commanded[lamp]:
                self._on_since[lamp] = now
            elif not on:
                self._on_since.pop(lamp, None)
        self._commanded = list(desired)

    def _require_connected(self, step: str) -> None:
        """Refuse to talk before connect() / after close()."""
        if not self._connected:
            raise Disconnected(self.device, step, "not connected (call connect() first)")

    def _off_and_read_back(self) -> LampReadback:
        """Write every run off and read every unit back; after a lost link, once more on a fresh connection."""
        failures: list[str] = []
        for fresh in (False, True):
            if fresh:
                self._transport.close()
                try:
                    self._transport.connect("final off: reconnect")
                except DeviceError as exc:
                    return LampReadback.unknown(self.device, _failures([*failures, exc.detail]))
            lost = False
            for unit in self._units:
                for start, lamps in self._runs(unit):
                    try:
                        self._bus("final off", self._transport.write_coils, unit, start, [False] * len(lamps))
                    except DeviceError as exc:
                        failures.append(f"switch-off of unit {unit}: {exc.detail}")
                        lost = lost or isinstance(exc, LINK_LOST)
            self._set_commanded([False] * self.n_lamps)
            try:
                states = [False] * self.n_lamps
                for unit in self._units:
                    for lamp, on in self._read_unit(unit, "final off: read back"):
                        states[lamp] = on
            except DeviceError as exc:
                failures.append(f"read-back: {exc.detail}")
                if fresh or not isinstance(exc, LINK_LOST):
                    return LampReadback.unknown(self.device, _failures(failures))
                continue
            lamps_on = tuple(lamp for lamp, on in enumerate(states) if on)
            if not (lamps_on and lost and not fresh):
                return LampReadback(self.device, True, lamps_on, _failures(failures))
        raise AssertionError("unreachable")  # pragma: no cover

    def _best_effort_off(self, step: str, cause: BaseException | None) -> None:
        """Write every coil off, one attempt per run, logging instead of raising."""
        if not self._connected:
            return
        why = f" after {type(cause).__name__}: {cause}" if cause is not None else ""
        log.error("%s: %s failed%s; switching all lamps off", self.device, step, why)
        if not self._lock.acquire(timeout=10):
            log.error("%s: emergency all-off skipped: bus lock held", self.device)
            return
        try:
            for unit in self._units:
                for start, lamps in self._runs(unit):
                    try:
                        self._pace()
                        self._transport.write_coils(unit, start, [False] * len(lamps), step=f"{step}: emergency off")
                    except Exception as exc:
                        log.error("%s: emergency off of unit %d failed: %s", self.device, unit, exc)
                    finally:
                        self._last_frame = time.monotonic()
            self._set_commanded([False] * self.n_lamps)
        finally:
            self._lock.release()

    # ------------------------------------------------------------- watchdog
    def _start_watchdog(self) -> None:
        """Start the max-on-time thread (no strong reference to self)."""
        if self.config.max_on_time <= 0 or (self._watchdog is not None and self._watchdog.is_alive()):
            return
        self._stop.clear()
        period = min(0.1, self.config.max_on_time / 4)
        self._watchdog = threading.Thread(
            target=_watchdog_loop, args=(weakref.ref(self), self._stop, period), name=f"{self.device} watchdog",
            daemon=True,
        )
        self._watchdog.start()

    def _stop_watchdog(self) -> None:
        """Stop the watchdog thread."""
        self._stop.set()
        if self._watchdog is not None and self._watchdog is not threading.current_thread():
            self._watchdog.join(timeout=5)
        self._watchdog = None

    def _expire(self) -> None:
        """Switch off every lamp on longer than max_on_time."""
        limit = self.config.max_on_time
        with self._lock:
            if not self._connected:
                return
            now = time.monotonic()
            for lamp in sorted(lp for lp, since in self._on_since.items() if now - since >= limit):
                log.warning("%s: lamp %d on longer than max_on_time %.3g s; switching it off", self.device, lamp, limit)
                self.watchdog_trips.append(lamp)
                try:
                    self.off(lamp)
                except DeviceError as exc:
                    log.error("%s: watchdog could not switch lamp %d off: %s", self.device, lamp, exc)


def _failures(failures: list[str]) -> str:
    """The first failure of a final switch-off and how many more there were ('' if none)."""
    if not failures:
        return ""
    more = len(failures) - 1
    return failures[0] + (f" (and {more} more failed request{'s' if more > 1 else ''})" if more else "")


def _watchdog_loop(ref: weakref.ref[LampBank], stop: threading.Event, period: float) -> None:
    """Body of the watchdog thread; ends when the bank is closed or garbage-collected."""
    while not stop.wait(period):
        bank = ref()
        if bank is None:
            return
        try:
            bank._expire()
        except Exception as exc:  # the watchdog must keep running
            log.error("%s: watchdog error: %s", bank.device, exc)
        del bank


def _all_off_at_exit(ref: weakref.ref[LampBank]) -> None:
    """atexit hook: switch a still-open bank off (best effort)."""
    bank = ref()
    if bank is None or not bank._connected:
        return
    bank._stop.set()
    try:
        bank.shut_off()
    finally:
        bank._transport.close()
        bank._connected = False
