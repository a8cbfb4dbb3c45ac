"""Serial client of the turntable digitizer: identify, status, home, range/texture scan, abort."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from enum import StrEnum
from pathlib import Path

import serial

from drivers import dropfolder
from drivers.closing import ClosesOnExit
from drivers.config import DigitizerConfig
from drivers.digitizer_protocol import (
    MAX_LINE,
    NOT_ACCEPTED,
    ErrorCode,
    ErrReply,
    FramingError,
    Reply,
    decode,
    encode,
)
from drivers.errors import (
    DeviceBusy,
    DeviceError,
    DeviceFault,
    DeviceTimeout,
    Disconnected,
    ImageError,
    ProtocolError,
)

log = logging.getLogger(__name__)
POLL = 0.02
ProgressCallback = Callable[[int], None]


class ScanKind(StrEnum):
    """What the head records in one turn."""

    RANGE = "RANGE"
    TEXTURE = "TEXTURE"

    @classmethod
    def of(cls, kind: str | ScanKind) -> ScanKind:
        """Accept 'range' / 'texture' in any case."""
        try:
            return cls(str(kind.value if isinstance(kind, ScanKind) else kind).upper())
        except ValueError:
            raise ValueError(f"scan kind must be 'range' or 'texture', got {kind!r}") from None


@dataclass(frozen=True)
class Identity:
    """The `IDN` reply."""

    vendor: str
    model: str
    serial: str
    firmware: str


@dataclass(frozen=True)
class Status:
    """The `STAT` reply: IDLE (last completed scan id), BUSY (scan id, kind, percent) or ERROR (code)."""

    state: str
    last_id: int = 0
    scan_id: int | None = None
    kind: str | None = None
    percent: int | None = None
    code: int | None = None

    @classmethod
    def parse(cls, reply: Reply) -> Status:
        """Parse `STAT IDLE <last>` / `STAT BUSY <id> <kind> <pct>` / `STAT ERROR <code>` (ValueError if not)."""
        state = reply.args[0] if reply.args else ""
        if state == "IDLE" and len(reply.args) == 2:
            return cls("IDLE", last_id=reply.int_arg(1))
        if state == "BUSY" and len(reply.args) == 4:
            return cls("BUSY", scan_id=reply.int_arg(1), kind=reply.args[2], percent=reply.int_arg(3))
        if state == "ERROR" and len(reply.args) == 2:
            return cls("ERROR", code=reply.int_arg(1))
        raise ValueError(f"malformed STAT reply {reply.text!r}")


@dataclass(frozen=True)
class _Garbled:
    """A received line that failed framing or checksum."""

    detail: str


class Digitizer(ClosesOnExit):
    """Thin client of the digitizer's line protocol over a serial port or pyserial URL."""

    def __init__(self, config: DigitizerConfig, port: str | None = None) -> None:
        if port is not None:
            config = replace(config, port=port)
        self.config = config
        self.device = f"{config.name} ({config.port})"
        self._buf = bytearray()
        try:
            self._port = serial.serial_for_url(
                config.port,
                baudrate=config.baudrate,
                timeout=POLL,
                write_timeout=config.timeout,
                exclusive=True,
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise Disconnected(self.device, "open port", str(exc)) from exc

    def close(self) -> None:
        """Close the port (idempotent)."""
        if self._port.is_open:
            self._port.close()

    # ----------------------------------------------------------------- commands
    def identify(self) -> Identity:
        """`IDN?` (retried on timeout or garbling)."""
        reply = self._query("IDN?", "IDN", "identify")
        parts = [p.strip() for p in reply.text.split(",")]
        if len(parts) != 4:
            raise ProtocolError(self.device, "identify", f"IDN reply needs 4 comma-separated fields: {reply.text!r}")
        return Identity(*parts)

    def status(self) -> Status:
        """`STAT?` (retried on timeout or garbling)."""
        return self._status("status")

    def home(self) -> None:
        """`HOME`, waiting up to home_timeout; re-sent only if the device says it could not read it."""
        step, attempts = "home", 0
        while True:
            self._discard_input(step)
            self._send("HOME", step)
            try:
                self._await("HOME", "OK HOME", step, time.monotonic() + self.config.home_timeout)
                return
            except ProtocolError as exc:
                if exc.code not in NOT_ACCEPTED or attempts >= self.config.retries:
                    raise
                attempts += 1
                log.warning("%s: %s: device did not accept HOME (%s); sending again (%d/%d)",
                            self.device, step, exc.detail, attempts, self.config.retries)

    def clear(self) -> None:
        """`CLEAR`: leave the ERROR state (idempotent, retried)."""
        self._query("CLEAR", "OK CLEAR", "clear")

    def abort(self) -> int | None:
        """`ABORT` (idempotent, retried); returns the id of the scan it stopped, if any."""
        reply = self._query("ABORT", "OK ABORT", "abort")
        return int(reply.args[1]) if len(reply.args) > 1 and reply.args[1].isdigit() else None

    def scan(
        self, kind: str | ScanKind, progress: ProgressCallback | None = None, timeout: float | None = None
    ) -> Path:
        """Trigger one scan, follow it to DONE and return the image's drop-folder path."""
        kind = ScanKind.of(kind)
        step = f"{kind.value.lower()} scan"
        total = self.config.scan_timeout if timeout is None else timeout
        before = self._status(step)
        if before.state == "BUSY":
            raise DeviceBusy(self.device, step, ErrorCode.BUSY, f"scan {before.scan_id} is still running")
        if before.state == "ERROR":
            raise DeviceFault(self.device, step, before.code or 0, "device reports a fault; clear() it first")
        run = _ScanRun(self, kind, before.last_id, progress, total, step)
        try:
            relative = run.execute()
        except Disconnected:
            raise
        except BaseException:
            self._abort_quietly(step)
            raise
        return self._collect(relative, step)

    # ------------------------------------------------------------ line level
    def _status(self, step: str) -> Status:
        """STAT? as a retried query."""
        reply = self._query("STAT?", "STAT", step)
        try:
            return Status.parse(reply)
        except ValueError as exc:
            raise ProtocolError(self.device, step, str(exc)) from exc

    def _query(self, command: str, expect: str, step: str, retries: int | None = None) -> Reply:
        """Send a retry-safe command and wait for its reply, re-sending on timeout or garbling."""
        retries = self.config.retries if retries is None else retries
        last: DeviceError | None = None
        for attempt in range(retries + 1):
            if attempt:
                log.warning("%s: %s: %s; retry %d/%d", self.device, step, last and last.detail, attempt, retries)
            self._discard_input(step)
            self._send(command, step)
            try:
                return self._await(command, expect, step, time.monotonic() + self.config.timeout)
            except (DeviceTimeout, ProtocolError) as exc:
                last = exc
        assert last is not None
        raise last

    def _await(self, command: str, expect: str, step: str, deadline: float) -> Reply:
        """Read lines until the expected reply or an ERR for this command; other lines are discarded."""
        keyword = command.split()[0]
        while True:
            item = self._next(deadline, step)
            if item is None:
                raise DeviceTimeout(self.device, step, f"no reply to {command} in time")
            if isinstance(item, _Garbled):
                raise ProtocolError(self.device, step, f"garbled reply to {command}: {item.detail}")
            if _matches(item, expect):
                return item
            if item.keyword == "ERR":
                err = self._parse_err(item, step)
                if err.command in (keyword, "-"):
                    raise self._err_exception(err, step)
            log.debug("%s: %s: discarding unrelated line %s %s", self.device, step, item.keyword, item.text)

    def _parse_err(self, reply: Reply, step: str) -> ErrReply:
        """ERR reply fields (ProtocolError if malformed)."""
        try:
            return ErrReply.parse(reply)
        except ValueError as exc:
            raise ProtocolError(self.device, step, str(exc)) from exc

    def _err_exception(self, err: ErrReply, step: str) -> DeviceError:
        """The typed error for an ERR reply."""
        detail = f"{err.command}: {err.text}"
        if err.code in (ErrorCode.BAD_CHECKSUM, ErrorCode.MALFORMED):
            return ProtocolError(self.device, step, f"device could not read the command (ERR {err.code}): {detail}",
                                 code=err.code)
        if err.code == ErrorCode.BUSY:
            return DeviceBusy(self.device, step, err.code, detail)
        return DeviceFault(self.device, step, err.code, detail)

    def _next(self, deadline: float, step: str) -> Reply | _Garbled | None:
        """The next decoded line, a _Garbled marker, or None at the deadline."""
        raw = self._read_line(deadline, step)
        if raw is None:
            return None
        try:
            payload = decode(raw)
        except FramingError as exc:
            log.warning("%s: %s: %s", self.device, step, exc)
            return _Garbled(str(exc))
        log.debug("%s <- %s", self.device, payload)
        return Reply.parse(payload)

    def _read_line(self, deadline: float, step: str) -> bytes | None:
        """Raw bytes of the next line (newline stripped), or None at the deadline."""
        while True:
            newline = self._buf.find(b"\n")
            if newline >= 0:
                line = bytes(self._buf[:newline])
                del self._buf[: newline + 1]
                return line
            if len(self._buf) > MAX_LINE:
                line = bytes(self._buf)
                self._buf.clear()
                return line
            if time.monotonic() >= deadline:
                return None
            try:
                self._buf += self._port.read(max(1, self._port.in_waiting))
            except (serial.SerialException, OSError) as exc:
                raise Disconnected(self.device, step, f"serial link lost: {exc}") from exc

    def _send(self, payload: str, step: str) -> None:
        """Write one framed line."""
        log.debug("%s -> %s", self.device, payload)
        try:
            self._port.write(encode(payload))
            self._port.flush()
        except serial.SerialTimeoutException as exc:
            raise DeviceTimeout(self.device, step, f"writing {payload} timed out") from exc
        except (serial.SerialException, OSError) as exc:
            raise Disconnected(self.device, step, f"serial link lost: {exc}") from exc

    def _discard_input(self, step: str) -> None:
        """Drop stale lines (late replies) before a new command."""
        try:
            waiting = self._port.in_waiting
            stale = bytes(self._buf) + (self._port.read(waiting) if waiting else b"")
        except (serial.SerialException, OSError) as exc:
            raise Disconnected(self.device, step, f"serial link lost: {exc}") from exc
        self._buf.clear()
        if stale:
            log.debug("%s: %s: discarding stale input %r", self.device, step, stale)

    def _abort_quietly(self, step: str) -> None:
        """Best-effort ABORT on an error path; never raises."""
        try:
            self._query("ABORT", "OK ABORT", f"{step}: abort", retries=1)
        except DeviceError as exc:
            log.warning("%s: %s: best-effort abort failed: %s", self.device, step, exc)

    def _collect(self, relative: str, step: str) -> Path:
        """Resolve the DONE path, wait for the file and check it."""
        try:
            path = dropfolder.resolve(self.config.drop_folder, relative)
        except ValueError as exc:
            raise ProtocolError(self.device, step, str(exc)) from exc
        if not dropfolder.wait_for_file(path, self.config.image_timeout, self.config.image_settle):
            raise DeviceTimeout(self.device, f"{step}: wait for image",
                                f"{path} did not appear within {self.config.image_timeout:.3g} s")
        if self.config.verify_images:
            try:
                dropfolder.check_exr(path)
            except ValueError as exc:
                raise ImageError(self.device, f"{step}: check image", str(exc)) from exc
        return path


class _ScanRun:
    """One scan conversation: trigger without double-sending, follow progress, recover lost lines by query."""

    def __init__(self, dig: Digitizer, kind: ScanKind, last_id: int, progress: ProgressCallback | None,
                 total: float, step: str) -> None:
        self.dig, self.kind, self.last_id, self.progress = dig, kind, last_id, progress
        self.total, self.step = total, step
        self.cfg = dig.config
        self.deadline = time.monotonic() + total
        self.scan_id: int | None = None
        self.sent = 0
        self.sent_at = 0.0
        self.activity = 0.0
        self.query: str | None = None
        self.query_deadline = 0.0
        self.query_tries = 0

    def execute(self) -> str:
        """Run until DONE; return the reported relative path."""
        self._send_scan()
        while True:
            if time.monotonic() >= self.deadline:
                which = f"scan {self.scan_id}" if self.scan_id is not None else "SCAN"
                raise DeviceTimeout(self.dig.device, self.step, f"{which} not done within {self.total:.3g} s")
            item = self.dig._next(min(self._timer(), self.deadline), self.step)
            if item is None:
                if time.monotonic() < self.deadline:
                    self._on_silence()
                continue
            if isinstance(item, _Garbled):
                self._on_garbled(item.detail)
                continue
            try:
                done = self._on_reply(item)
            except ValueError as exc:
                self._on_garbled(str(exc))
                continue
            if done is not None:
                return done

    # -------------------------------------------------------------- actions
    def _send_scan(self) -> None:
        """Send (or re-send, once refusal is confirmed) the SCAN command."""
        self.dig._discard_input(self.step)
        self.dig._send(f"SCAN {self.kind.value}", self.step)
        self.sent += 1
        self.sent_at = time.monotonic()

    def _ask(self, query: str, retry: bool = False) -> None:
        """Send a retry-safe query whose reply arrives as an event."""
        self.query_tries = self.query_tries + 1 if retry else 1
        self.query = query
        self.query_deadline = time.monotonic() + self.cfg.timeout
        self.dig._send(query, self.step)

    def _accept(self, scan_id: int, how: str) -> None:
        """The device runs our scan."""
        self.scan_id = scan_id
        self.activity = time.monotonic()
        if how != "ACK":
            log.warning("%s: %s: ACK lost; scan %d confirmed by %s", self.dig.device, self.step, scan_id, how)

    def _not_accepted(self, reason: str, code: int | None) -> None:
        """The device confirmed it did not take the SCAN: send again within the retry budget."""
        if self.sent > self.cfg.retries:
            detail = f"SCAN not accepted after {self.sent} tries: {reason}"
            if code == ErrorCode.BUSY:
                raise DeviceBusy(self.dig.device, self.step, code, detail)
            if code is not None:
                raise ProtocolError(self.dig.device, self.step, detail, code=code)
            raise DeviceTimeout(self.dig.device, self.step, detail)
        log.warning("%s: %s: SCAN not accepted (%s); sending it again (%d/%d)",
                    self.dig.device, self.step, reason, self.sent, self.cfg.retries)
        self.query = None
        time.sleep(self.cfg.retry_delay)
        self._send_scan()

    # --------------------------------------------------------------- events
    def _timer(self) -> float:
        """When silence becomes an event."""
        if self.query is not None:
            return self.query_deadline
        if self.scan_id is None:
            return self.sent_at + self.cfg.timeout
        return self.activity + self.cfg.progress_timeout

    def _on_silence(self) -> None:
        """Nothing arrived in time: ask (or ask again) what the device is doing."""
        if self.query is not None:
            if self.query_tries > self.cfg.retries:
                raise DeviceTimeout(self.dig.device, self.step,
                                    f"no reply to {self.query} after {self.query_tries} tries")
            log.warning("%s: %s: no reply to %s; asking again", self.dig.device, self.step, self.query)
            self._ask(self.query, retry=True)
        else:
            why = "no ACK to SCAN" if self.scan_id is None else f"no progress from scan {self.scan_id}"
            log.warning("%s: %s: %s in time; asking STAT?", self.dig.device, self.step, why)
            self._ask("STAT?")

    def _on_garbled(self, detail: str) -> None:
        """A line we cannot read might have been the ACK or the DONE: find out by query."""
        if self.query is not None:
            if self.query_tries > self.cfg.retries:
                raise ProtocolError(self.dig.device, self.step, f"garbled replies to {self.query}: {detail}")
            self._ask(self.query, retry=True)
        else:
            self._ask("STAT?")

    def _on_reply(self, r: Reply) -> str | None:
        """Handle one decoded line; return the DONE path when our scan completed."""
        mine = self.scan_id
        if r.keyword in ("ACK", "PROG", "DONE") and r.args:
            sid = r.int_arg(0)
            if mine is None and sid > self.last_id:
                if r.keyword == "ACK" and r.args[1:2] != (self.kind.value,):
                    raise ProtocolError(self.dig.device, self.step, f"ACK for the wrong kind of scan: {r.text!r}")
                self._accept(sid, "ACK" if r.keyword == "ACK" else f"a {r.keyword} line")
                mine = sid
            if sid != mine:
                log.debug("%s: %s: ignoring line of scan %d", self.dig.device, self.step, sid)
                return None
            self.activity = time.monotonic()
            if r.keyword == "PROG" and self.progress is not None:
                self.progress(r.int_arg(1))
            if r.keyword == "DONE":
                path = r.text.split(" ", 1)[1].strip() if " " in r.text else ""
                if not path:
                    raise ValueError(f"DONE without a path: {r.text!r}")
                return path
            return None
        if r.keyword == "STAT":
            if self.query == "STAT?":  # an unsolicited STAT line is a stale reply: never act on it
                self._on_status(Status.parse(r))
            return None
        if r.keyword == "ERR":
            self._on_err(self.dig._parse_err(r, self.step))
            return None
        log.debug("%s: %s: ignoring %s %s", self.dig.device, self.step, r.keyword, r.text)
        return None

    def _on_status(self, st: Status) -> None:
        """Resolve an ambiguity from the reply to our STAT?."""
        self.query = None
        if st.state == "ERROR":
            raise DeviceFault(self.dig.device, self.step, st.code or 0, "device entered its fault state")
        if st.state == "BUSY":
            if self.scan_id is None and st.scan_id is not None and st.scan_id > self.last_id:
                self._accept(st.scan_id, "STAT?")
            elif st.scan_id == self.scan_id:
                self.activity = time.monotonic()
            else:
                raise ProtocolError(self.dig.device, self.step, f"device runs scan {st.scan_id}, not ours")
            return
        if self.scan_id is None:
            if st.last_id > self.last_id:
                self._accept(st.last_id, "STAT? (already complete)")
                self._ask(f"DONE? {st.last_id}")
            else:
                self._not_accepted("device idle after SCAN", None)
        elif st.last_id >= self.scan_id:
            log.warning("%s: %s: DONE of scan %d lost; asking DONE?", self.dig.device, self.step, self.scan_id)
            self._ask(f"DONE? {self.scan_id}")
        else:
            raise DeviceFault(self.dig.device, self.step, ErrorCode.HARDWARE_FAULT,
                              f"scan {self.scan_id} stopped without completing")

    def _on_err(self, err: ErrReply) -> None:
        """An ERR line during the scan."""
        if err.command == "-" and self.query is not None:
            self._on_garbled(f"device could not read {self.query}")
        elif err.command in ("SCAN", "-"):
            if self.scan_id is None and err.code in NOT_ACCEPTED:
                self._not_accepted(f"ERR {err.code} {err.text}", err.code)
            else:
                raise self.dig._err_exception(err, self.step)
        elif self.query is not None and err.command == self.query.split()[0]:
            raise self.dig._err_exception(err, self.step)


def _matches(reply: Reply, expect: str) -> bool:
    """Does a reply start with the expected words (e.g. 'OK HOME')?"""
    words = expect.split()
    return reply.keyword == words[0] and reply.args[: len(words) - 1] == tuple(words[1:])
