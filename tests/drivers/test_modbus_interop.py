"""Interoperability: LampBank against a minimal Modbus TCP server written here from the spec, on raw sockets."""

# Modbus Application Protocol v1.1b3 / Messaging on TCP/IP v1.0b: MBAP header (transaction id, protocol id 0,
# length, unit id) then the PDU. FC 1 read coils, FC 5 write single coil (0xFF00 / 0x0000), FC 15 write multiple
# coils; coils pack LSB first; an exception answers fc | 0x80 with a code byte.

from __future__ import annotations

import socket
import struct
import threading
from collections.abc import Iterator

import pytest

from drivers.config import LampBankConfig, build_profile
from drivers.errors import DeviceFault
from drivers.lamp_bank import LampBank


class RawModbusServer:
    """A threaded Modbus TCP server with `n_coils` coils per known unit; nothing from pymodbus."""

    def __init__(self, units: tuple[int, ...], n_coils: int) -> None:
        self.coils = {unit: [False] * n_coils for unit in units}
        self.requests: list[tuple[int, int]] = []  # (unit, function code)
        self._sock = socket.create_server(("127.0.0.1", 0))
        self._sock.settimeout(0.05)
        self.port = self._sock.getsockname()[1]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._accept, daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop accepting and close the listener."""
        self._stop.set()
        self._thread.join(timeout=2)
        self._sock.close()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.settimeout(None)
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    @staticmethod
    def _recv_exact(conn: socket.socket, n: int) -> bytes:
        data = b""
        while len(data) < n:
            chunk = conn.recv(n - len(data))
            if not chunk:
                raise ConnectionError
            data += chunk
        return data

    def _serve(self, conn: socket.socket) -> None:
        with conn:
            try:
                while True:
                    tid, pid, length, unit = struct.unpack(">HHHB", self._recv_exact(conn, 7))
                    pdu = self._recv_exact(conn, length - 1)
                    reply = self._handle(unit, pdu) if pid == 0 else bytes([pdu[0] | 0x80, 0x01])
                    conn.sendall(struct.pack(">HHHB", tid, 0, len(reply) + 1, unit) + reply)
            except (ConnectionError, OSError):
                return

    def _handle(self, unit: int, pdu: bytes) -> bytes:
        fc = pdu[0]
        self.requests.append((unit, fc))
        if unit not in self.coils:
            return bytes([fc | 0x80, 0x0B])  # gateway target failed to respond
        coils = self.coils[unit]
        if fc == 1:
            start, count = struct.unpack(">HH", pdu[1:5])
            if not 1 <= count <= 2000 or start + count > len(coils):
                return bytes([fc | 0x80, 0x02])
            packed = bytearray((count + 7) // 8)
            for i in range(count):
                if coils[start + i]:
                    packed[i // 8] |= 1 << (i % 8)
            return bytes([fc, len(packed)]) + bytes(packed)
        if fc == 5:
            addr, value = struct.unpack(">HH", pdu[1:5])
            if value not in (0xFF00, 0x0000):
                return bytes([fc | 0x80, 0x03])
            if addr >= len(coils):
                return bytes([fc | 0x80, 0x02])
            coils[addr] = value == 0xFF00
            return pdu[:5]
        if fc == 15:
            start, count, nbytes = struct.unpack(">HHB", pdu[1:6])
            data = pdu[6 : 6 + nbytes]
            if nbytes != (count + 7) // 8 or start + count > len(coils):
                return bytes([fc | 0x80, 0x02])
            for i in range(count):
                coils[start + i] = bool(data[i // 8] >> (i % 8) & 1)
            return pdu[:5]
        return bytes([fc | 0x80, 0x01])

    def lamps_on(self, bank: LampBank) -> list[int]:
        """Lamps whose coil is set, through the bank's profile."""
        return [lamp for lamp, (unit, coil) in enumerate(bank.profile.mapping) if self.coils[unit][coil]]


@pytest.fixture
def raw_server() -> Iterator[RawModbusServer]:
    server = RawModbusServer(units=(1, 2), n_coils=32)
    yield server
    server.close()


def test_lamp_bank_interoperates_with_a_spec_written_server(raw_server: RawModbusServer) -> None:
    cfg = LampBankConfig(host="127.0.0.1", port=raw_server.port, timeout=0.5, inter_frame_delay=0.0)
    raw_server.coils[1][5] = raw_server.coils[2][7] = True
    with LampBank(cfg) as bank:
        assert raw_server.lamps_on(bank) == []  # connect switched all off
        bank.set_only([0, 29, 30, 59])
        assert raw_server.lamps_on(bank) == [0, 29, 30, 59]
        assert raw_server.coils[2][0] and raw_server.coils[2][29] and not any(raw_server.coils[2][30:])
        bank.on(44)
        bank.off(0)
        assert raw_server.lamps_on(bank) == [29, 30, 44, 59]
        assert [i for i, on in enumerate(bank.read_states()) if on] == [29, 30, 44, 59]
    assert raw_server.lamps_on(bank) == []
    assert {fc for _, fc in raw_server.requests} == {1, 5, 15}
    assert {unit for unit, _ in raw_server.requests} == {1, 2}


def test_exception_from_a_spec_written_server_is_a_typed_error(raw_server: RawModbusServer) -> None:
    # a profile that puts lamps beyond the board's 32 coils makes the server answer exception 2
    profile = build_profile("one-64ch", {})
    cfg = LampBankConfig(host="127.0.0.1", port=raw_server.port, timeout=0.5, profile=profile)
    with pytest.raises(DeviceFault) as err:
        LampBank(cfg).connect()
    assert err.value.code == 2 and "illegal data address" in str(err.value)
