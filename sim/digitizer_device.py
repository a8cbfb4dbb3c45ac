"""Simulated digitizer: answers the line protocol on a real pty, turns, renders, and drops EXR images."""

from __future__ import annotations

import json
import logging
import os
import select
import threading
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import OpenEXR

from sim.relay_board import LampState, Trigger

log = logging.getLogger(__name__)
RenderRange = Callable[[], np.ndarray]
RenderTexture = Callable[[frozenset[int]], np.ndarray]
MAX_LINE = 512
KINDS = ("RANGE", "TEXTURE")


def checksum(payload: bytes) -> int:
    """XOR of the payload bytes (docs/digitizer-protocol.md)."""
    value = 0
    for byte in payload:
        value ^= byte
    return value


def frame(payload: str) -> bytes:
    """`<payload>*HH\\n`."""
    data = payload.encode("ascii")
    return data + b"*%02X\n" % checksum(data)


def unframe(line: bytes) -> tuple[str | None, int]:
    """(payload, 0) for a good line, else (None, error code 10 bad checksum / 11 malformed)."""
    line = line.rstrip(b"\r")
    payload, star, given = line.rpartition(b"*")
    if not star or len(given) != 2 or not line.isascii():
        return None, 11
    try:
        ok = int(given, 16) == checksum(payload)
    except ValueError:
        return None, 11
    if not ok:
        return None, 10
    text = payload.decode("ascii")
    return (text, 0) if text.isprintable() else (None, 11)


@dataclass
class DigitizerFaults:
    """Injectable digitizer faults; Trigger events: command keyword / PROG / DONE (replies), RANGE / TEXTURE (scans)."""

    drop_reply: Trigger = field(default_factory=Trigger)
    delay_reply: Trigger = field(default_factory=Trigger)
    delay_seconds: float = 2.0
    corrupt_reply: Trigger = field(default_factory=Trigger)
    corrupt_command: Trigger = field(default_factory=Trigger)
    busy: Trigger = field(default_factory=Trigger)
    hardware_fault: Trigger = field(default_factory=Trigger)
    disconnect_mid_scan: Trigger = field(default_factory=Trigger)
    fault_at_percent: int = 50
    file_late: Trigger = field(default_factory=Trigger)
    file_delay: float = 1.0
    file_truncated: Trigger = field(default_factory=Trigger)


@dataclass
class _Scan:
    """The scan in progress."""

    scan_id: int
    kind: str
    percent: int = 0
    abort: threading.Event = field(default_factory=threading.Event)


class DigitizerDevice:
    """The turntable range-finder behind a pty: `port` is the path a driver opens."""

    def __init__(
        self,
        drop_folder: str | Path,
        render_range: RenderRange,
        render_texture: RenderTexture,
        lamp_state: LampState | None = None,
        *,
        scan_seconds: float = 1.0,
        progress_steps: int = 10,
        home_seconds: float = 0.1,
        faults: DigitizerFaults | None = None,
        identity: tuple[str, str, str, str] = ("refscan", "CW3030RGB-SIM", "SIM0001", "1.0"),
    ) -> None:
        self.drop_folder = Path(drop_folder)
        self.render_range, self.render_texture, self.lamp_state = render_range, render_texture, lamp_state
        self.scan_seconds, self.progress_steps, self.home_seconds = scan_seconds, max(1, progress_steps), home_seconds
        self.faults = faults if faults is not None else DigitizerFaults()
        self.identity = identity
        self.scans_started = 0
        self.commands: deque[str] = deque(maxlen=1000)  # recent command payloads, for tests and debugging
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.port = os.ttyname(self._slave)
        self._write_lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._scan: _Scan | None = None
        self._worker: threading.Thread | None = None
        self._timers: list[threading.Timer] = []
        self._error: int | None = None
        self._last_id = 0
        self._completed: dict[int, str] = {}
        self._stop = threading.Event()
        self._hangup = threading.Event()
        self._reader = threading.Thread(target=self._serve, name="digitizer device", daemon=True)

    # ------------------------------------------------------------------ API
    def start(self) -> DigitizerDevice:
        """Start answering on the pty."""
        self.drop_folder.mkdir(parents=True, exist_ok=True)
        self._reader.start()
        log.info("digitizer device on %s, drop folder %s", self.port, self.drop_folder)
        return self

    def stop(self) -> None:
        """Stop any scan, stop answering and release the pty (idempotent)."""
        self._stop.set()
        with self._state_lock:
            if self._scan is not None:
                self._scan.abort.set()
        if self._worker is not None:
            self._worker.join(timeout=5)
        for timer in self._timers:
            timer.cancel()
        if self._reader.is_alive():
            self._reader.join(timeout=5)
        self._close_master()
        if self._slave >= 0:
            os.close(self._slave)
            self._slave = -1

    @property
    def connected(self) -> bool:
        """False once a disconnect fault has hung up the line."""
        return self._master >= 0

    @property
    def last_id(self) -> int:
        """Id of the last completed scan (0 = none)."""
        with self._state_lock:
            return self._last_id

    def __enter__(self) -> DigitizerDevice:
        return self.start() if not self._reader.is_alive() else self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    # -------------------------------------------------------------- line I/O
    def _serve(self) -> None:
        """Reader thread: collect lines and answer them in order."""
        buf = bytearray()
        while not self._stop.is_set():
            if self._hangup.is_set():
                self._close_master()
                return
            try:
                ready, _, _ = select.select([self._master], [], [], 0.05)
                data = os.read(self._master, 4096) if ready else b""
            except (OSError, ValueError):
                time.sleep(0.05)
                continue
            buf += data
            while b"\n" in buf:
                line, _, rest = bytes(buf).partition(b"\n")
                buf = bytearray(rest)
                self._handle(line)
            if len(buf) > MAX_LINE:
                buf.clear()
                self._send("ERR 11 - line too long", "-")

    def _close_master(self) -> None:
        """Hang up the line (only the reader thread and stop() call this)."""
        with self._write_lock:
            fd, self._master = self._master, -1
            if fd >= 0:
                os.close(fd)

    def _send(self, payload: str, event: str) -> None:
        """Write one line, subject to the reply faults."""
        f = self.faults
        if f.drop_reply.fire(event):
            log.warning("digitizer fault: dropping %r", payload)
            return
        if f.delay_reply.fire(event):
            log.warning("digitizer fault: delaying %r by %.3g s", payload, f.delay_seconds)
            time.sleep(f.delay_seconds)
        data = frame(payload)
        if f.corrupt_reply.fire(event):
            log.warning("digitizer fault: corrupting %r", payload)
            data = data[:1] + bytes([data[1] ^ 0x01]) + data[2:]
        with self._write_lock:
            if self._master < 0:
                return
            try:
                os.write(self._master, data)
            except BlockingIOError:
                log.warning("digitizer: nobody reads the line; dropped %r", payload)
            except OSError as exc:
                log.warning("digitizer: write failed: %s", exc)

    # -------------------------------------------------------------- commands
    def _handle(self, raw: bytes) -> None:
        """Answer one command line."""
        if not raw.rstrip(b"\r"):
            return
        payload, bad = unframe(raw)
        if payload is None:
            self._send(f"ERR {bad} - {'bad checksum' if bad == 10 else 'malformed line'}", "-")
            return
        keyword, _, arg = payload.partition(" ")
        self.commands.append(payload)
        if self.faults.corrupt_command.fire(keyword):
            log.warning("digitizer fault: command %r arrives corrupted", payload)
            self._send("ERR 10 - bad checksum", "-")
            return
        if self.faults.busy.fire(keyword):
            log.warning("digitizer fault: answering busy to %r", payload)
            self._send(f"ERR 30 {keyword} busy", keyword)
            return
        handler = {
            "IDN?": self._idn, "STAT?": self._stat, "HOME": self._home, "SCAN": self._start_scan,
            "ABORT": self._abort, "CLEAR": self._clear, "DONE?": self._done_query,
        }.get(keyword)
        if handler is None:
            self._send(f"ERR 20 {keyword} unknown command", keyword)
            return
        handler(arg.strip())

    def _idn(self, arg: str) -> None:
        """IDN?"""
        self._send("IDN " + ",".join(self.identity), "IDN?")

    def _stat(self, arg: str) -> None:
        """STAT?"""
        with self._state_lock:
            if self._error is not None:
                reply = f"STAT ERROR {self._error}"
            elif self._scan is not None:
                reply = f"STAT BUSY {self._scan.scan_id} {self._scan.kind} {self._scan.percent}"
            else:
                reply = f"STAT IDLE {self._last_id}"
        self._send(reply, "STAT?")

    def _refusal(self, keyword: str) -> str | None:
        """ERR payload if the device cannot take a motion command now."""
        with self._state_lock:
            if self._scan is not None:
                return f"ERR 30 {keyword} busy: scan {self._scan.scan_id} running"
            if self._error is not None:
                return f"ERR 31 {keyword} fault {self._error} pending, send CLEAR"
        return None

    def _home(self, arg: str) -> None:
        """HOME: turn back to angle 0."""
        refusal = self._refusal("HOME")
        if refusal:
            self._send(refusal, "HOME")
            return
        time.sleep(self.home_seconds)
        self._send("OK HOME", "HOME")

    def _start_scan(self, arg: str) -> None:
        """SCAN RANGE|TEXTURE: ACK, then a worker turns and reports."""
        kind = arg.upper()
        if kind not in KINDS:
            self._send(f"ERR 21 SCAN expected RANGE or TEXTURE, got {arg!r}", "SCAN")
            return
        refusal = self._refusal("SCAN")
        if refusal:
            self._send(refusal, "SCAN")
            return
        with self._state_lock:
            self.scans_started += 1
            scan = self._scan = _Scan(self.scans_started, kind)
        self._send(f"ACK {scan.scan_id} {kind}", "SCAN")
        self._worker = threading.Thread(target=self._run_scan, args=(scan,), name=f"scan {scan.scan_id}", daemon=True)
        self._worker.start()

    def _abort(self, arg: str) -> None:
        """ABORT: stop the running scan (no DONE follows)."""
        with self._state_lock:
            scan = self._scan
            if scan is not None:
                scan.abort.set()
                self._scan = None
        self._send(f"OK ABORT {scan.scan_id}" if scan else "OK ABORT", "ABORT")

    def _clear(self, arg: str) -> None:
        """CLEAR: leave the fault state."""
        with self._state_lock:
            self._error = None
        self._send("OK CLEAR", "CLEAR")

    def _done_query(self, arg: str) -> None:
        """DONE? <id>: repeat a completed scan's DONE line."""
        with self._state_lock:
            path = self._completed.get(int(arg)) if arg.isdigit() else None
        if path is None:
            self._send(f"ERR 40 DONE? unknown scan {arg}", "DONE?")
        else:
            self._send(f"DONE {int(arg)} {path}", "DONE?")

    # ------------------------------------------------------------------ scan
    def _run_scan(self, scan: _Scan) -> None:
        """Worker: turn (progress lines), render, drop the image, DONE."""
        f = self.faults
        lamps = self.lamp_state.lamps_on() if self.lamp_state is not None else frozenset()
        fault = f.hardware_fault.fire(scan.kind)
        hangup = f.disconnect_mid_scan.fire(scan.kind)
        rendered: dict[str, Any] = {}
        renderer = threading.Thread(target=self._render, args=(scan.kind, lamps, rendered), daemon=True)
        renderer.start()
        t0 = time.monotonic()
        self._send(f"PROG {scan.scan_id} 0", "PROG")
        for k in range(1, self.progress_steps + 1):
            percent = round(100 * k / self.progress_steps)
            if scan.abort.wait(max(0.0, t0 + self.scan_seconds * k / self.progress_steps - time.monotonic())):
                return
            if fault and percent >= f.fault_at_percent:
                self._fail(scan, 50, f"hardware fault: turntable stalled at {percent}%")
                return
            if hangup and percent >= f.fault_at_percent:
                log.warning("digitizer fault: hanging up mid-scan at %d%%", percent)
                self._hangup.set()
                return
            scan.percent = percent
            self._send(f"PROG {scan.scan_id} {percent}", "PROG")
        while renderer.is_alive():
            if scan.abort.wait(0.02):
                return
        if "error" in rendered:
            self._fail(scan, 51, f"frame grabber: {rendered['error']}")
            return
        relative = f"scan_{scan.scan_id:06d}_{scan.kind.lower()}.exr"
        late, truncated = f.file_late.fire(scan.kind), f.file_truncated.fire(scan.kind)
        if not late:
            self._write_image(relative, scan, rendered["image"], lamps, truncated)
        with self._state_lock:
            if self._scan is not scan:  # aborted meanwhile
                return
            self._completed[scan.scan_id] = relative
            self._last_id = scan.scan_id
            self._scan = None
        self._send(f"DONE {scan.scan_id} {relative}", "DONE")
        if late:
            log.warning("digitizer fault: image %s arrives %.3g s late", relative, f.file_delay)
            timer = threading.Timer(f.file_delay, self._write_image,
                                    args=(relative, scan, rendered["image"], lamps, truncated))
            timer.daemon = True
            self._timers = [t for t in self._timers if t.is_alive()] + [timer]
            timer.start()

    def _fail(self, scan: _Scan, code: int, text: str) -> None:
        """End a scan in the fault state."""
        with self._state_lock:
            if self._scan is scan:
                self._scan = None
            self._error = code
        self._send(f"ERR {code} SCAN {text}", "SCAN")

    def _render(self, kind: str, lamps: frozenset[int], out: dict[str, Any]) -> None:
        """Call the render hook and check its output."""
        try:
            if kind == "RANGE":
                image = np.asarray(self.render_range(), dtype=np.float32)
                if image.ndim != 2:
                    raise ValueError(f"render_range returned shape {image.shape}, expected [rows, cols]")
            else:
                image = np.asarray(self.render_texture(lamps), dtype=np.float32)
                if image.ndim != 3 or image.shape[2] != 3:
                    raise ValueError(f"render_texture returned shape {image.shape}, expected [rows, cols, 3]")
            out["image"] = np.ascontiguousarray(image)
        except Exception as exc:
            log.exception("digitizer render hook failed")
            out["error"] = f"{type(exc).__name__}: {exc}"

    def _write_image(self, relative: str, scan: _Scan, image: np.ndarray, lamps: frozenset[int],
                     truncated: bool) -> None:
        """Write the EXR under a temporary name and rename it into place (a truncation fault cuts it first)."""
        final = self.drop_folder / relative
        tmp = final.with_name(f".{final.name}.tmp")
        header = {
            "compression": OpenEXR.ZIP_COMPRESSION,
            "type": OpenEXR.scanlineimage,
            "scan_id": int(scan.scan_id),
            "kind": scan.kind.lower(),
            "lamps": json.dumps(sorted(lamps)),
        }
        channels = {("r" if scan.kind == "RANGE" else "RGB"): np.ascontiguousarray(image, dtype=np.float32)}
        with OpenEXR.File(header, channels) as exr:
            exr.write(str(tmp))
        if truncated:
            log.warning("digitizer fault: truncating %s", relative)
            os.truncate(tmp, tmp.stat().st_size // 2)
        os.replace(tmp, final)
