"""The simulated relay board: LampState, a real pymodbus server over TCP and RTU, faults, loopback-only binds."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import pytest
from pymodbus import FramerType
from pymodbus.client import ModbusSerialClient, ModbusTcpClient

from sim.relay_board import BindRefused, LampState, RelayBoard, Trigger, check_bind, is_loopback

TWO_32 = tuple((1, c) for c in range(30)) + tuple((2, c) for c in range(30))


@pytest.fixture
def state() -> LampState:
    return LampState(TWO_32, 32)


@pytest.fixture
def board(state: LampState) -> Iterator[RelayBoard]:
    with RelayBoard(state) as board:
        yield board


@pytest.fixture
def client(board: RelayBoard) -> Iterator[ModbusTcpClient]:
    host, port = board.address
    client = ModbusTcpClient(host, port=port, timeout=0.3, retries=0)
    assert client.connect()
    yield client
    client.close()


def test_lamp_state_derives_lamps_from_coils(state: LampState) -> None:
    state.write_coils(2, 0, [True, False, True])
    state.set_lamp(5, True)
    assert state.lamps_on() == {5, 30, 32}
    assert state.lamp_at(2, 2) == 32 and state.lamp_at(1, 31) is None
    state.write_coils(1, 30, [True, True])  # unmapped coils exist on the board but light nothing
    assert state.lamps_on() == {5, 30, 32} and state.coils(1)[31]
    with pytest.raises(IndexError):
        state.write_coils(1, 31, [True, True])


def test_lamp_state_is_thread_safe(state: LampState) -> None:
    def flip(lamp: int) -> None:
        for i in range(500):
            state.set_lamp(lamp, i % 2 == 0)
            _ = state.lamps_on()

    threads = [threading.Thread(target=flip, args=(lamp,)) for lamp in range(0, 60, 6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert state.lamps_on() == frozenset()


def test_coil_writes_reach_the_lamp_state(state: LampState, client: ModbusTcpClient) -> None:
    assert not client.write_coil(3, True, device_id=1).isError()
    assert not client.write_coils(0, [True, False, True], device_id=2).isError()
    assert state.lamps_on() == {3, 30, 32}
    assert client.read_coils(0, count=32, device_id=2).bits[:3] == [True, False, True]


def test_reads_show_the_lamp_state_even_when_changed_behind_the_server(
    state: LampState, client: ModbusTcpClient
) -> None:
    state.set_lamp(17, True)
    state.set_lamp(45, True)
    assert client.read_coils(17, count=1, device_id=1).bits[0]
    assert client.read_coils(0, count=32, device_id=2).bits[15]


def test_unknown_unit_and_bad_address_are_exceptions(client: ModbusTcpClient) -> None:
    rr = client.read_coils(0, count=8, device_id=9)
    assert rr.isError() and rr.exception_code == 0x0B
    rr = client.read_coils(30, count=8, device_id=1)
    assert rr.isError() and rr.exception_code == 2


def test_faults_exception_and_stuck_relays(board: RelayBoard, state: LampState, client: ModbusTcpClient) -> None:
    board.faults.exception_code = 6
    board.faults.exception = Trigger(times=1, match="write")
    rr = client.write_coil(0, True, device_id=1)
    assert rr.isError() and rr.exception_code == 6 and state.lamps_on() == frozenset()
    board.stick(4, True)
    board.stick(5, False)
    assert state.is_on(4)
    client.write_coils(4, [False, True], device_id=1)
    assert client.read_coils(4, count=2, device_id=1).bits[:2] == [True, False]
    board.stick(4, None)
    client.write_coil(4, False, device_id=1)
    assert state.lamps_on() == frozenset()


def test_drop_connection_closes_the_tcp_link(board: RelayBoard, client: ModbusTcpClient) -> None:
    board.faults.drop_connection = Trigger(times=1, after=1)
    assert not client.read_coils(0, count=8, device_id=1).isError()
    with pytest.raises(Exception, match="[Cc]onnection"):
        client.read_coils(0, count=8, device_id=1)
    assert not client.read_coils(0, count=8, device_id=1).isError()  # a new connection works
    assert board.operations == 3


def test_rtu_board_on_a_pty_link(state: LampState) -> None:
    with RelayBoard(state, transport="rtu", baudrate=115200) as board:
        assert board.serial_port.startswith("/dev/")
        with pytest.raises(AttributeError):
            _ = board.address
        client = ModbusSerialClient(board.serial_port, framer=FramerType.RTU, baudrate=115200, timeout=0.3, retries=0)
        assert client.connect()
        try:
            assert not client.write_coils(0, [True] * 30, device_id=2).isError()
            assert state.lamps_on() == frozenset(range(30, 60))
            assert client.read_coils(0, count=30, device_id=2).bits[:30] == [True] * 30
        finally:
            client.close()


def test_trigger_counts_after_and_times() -> None:
    t = Trigger(times=2, after=1, match="write")
    assert [t.fire("read"), t.fire("write"), t.fire("write"), t.fire("write"), t.fire("write")] == [
        False, False, True, True, False]
    always = Trigger(times=-1)
    assert all(always.fire(e) for e in ("read", "write", "x"))
    with pytest.raises(ValueError, match="times"):
        Trigger.from_table({"times": "1"}, "f")
    assert Trigger.from_table({"times": 1, "match": "read"}, "f") == Trigger(times=1, match="read")


@pytest.mark.parametrize("host", ["127.0.0.1", "127.0.0.2", "::1", "localhost"])
def test_loopback_hosts_are_allowed(host: str) -> None:
    assert is_loopback(host)
    check_bind(host, allow_non_loopback=False)


@pytest.mark.parametrize("host", ["0.0.0.0", "", "192.168.1.50", "::", "example.org"])
def test_non_loopback_binds_are_refused_unless_allowed(host: str, state: LampState) -> None:
    with pytest.raises(BindRefused, match="allow_non_loopback"):
        RelayBoard(state, host=host)
    check_bind(host, allow_non_loopback=True)
