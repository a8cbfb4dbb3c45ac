"""The digitizer line codec, reply parsing and drop-folder helpers (pure functions)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenEXR
import pytest

from drivers import dropfolder
from drivers.digitizer import ScanKind, Status
from drivers.digitizer_protocol import ErrReply, FramingError, Reply, checksum, decode, encode


def test_checksum_is_xor_of_payload_bytes_in_hex() -> None:
    assert checksum("IDN?") == f"{0x49 ^ 0x44 ^ 0x4E ^ 0x3F:02X}" == "7C"
    assert encode("STAT?") == b"STAT?*2D\n"


def test_round_trip_and_lower_case_and_cr() -> None:
    for payload in ("IDN refscan,CW,1,1.0", "PROG 12 40", "DONE 3 a b/c.exr"):
        assert decode(encode(payload)[:-1]) == payload
    assert decode(b"STAT?*2d\r") == "STAT?"


@pytest.mark.parametrize("line", [b"STAT?*2E", b"STAT?", b"STAT?*2", b"ST\xffT?*2D", b"STAX?*2D", b"S\x01*52"])
def test_garbled_lines_are_rejected(line: bytes) -> None:
    with pytest.raises(FramingError):
        decode(line)


def test_unsendable_payloads_are_refused() -> None:
    for payload in ("A*B", "A\nB", "caf\u00e9"):
        with pytest.raises(ValueError):
            encode(payload)


def test_reply_and_err_parsing() -> None:
    r = Reply.parse("ACK 12 TEXTURE")
    assert (r.keyword, r.args, r.int_arg(0)) == ("ACK", ("12", "TEXTURE"), 12)
    err = ErrReply.parse(Reply.parse("ERR 30 SCAN busy: scan 4 running"))
    assert (err.code, err.command, err.text) == (30, "SCAN", "busy: scan 4 running")
    assert ErrReply.parse(Reply.parse("ERR 10 -")).command == "-"
    with pytest.raises(ValueError):
        ErrReply.parse(Reply.parse("ERR x"))


def test_status_parsing() -> None:
    assert Status.parse(Reply.parse("STAT IDLE 7")) == Status("IDLE", last_id=7)
    assert Status.parse(Reply.parse("STAT BUSY 8 RANGE 40")) == Status("BUSY", scan_id=8, kind="RANGE", percent=40)
    assert Status.parse(Reply.parse("STAT ERROR 50")) == Status("ERROR", code=50)
    for bad in ("STAT", "STAT IDLE", "STAT BUSY 8", "STAT WEIRD 1", "STAT IDLE x"):
        with pytest.raises(ValueError):
            Status.parse(Reply.parse(bad))


def test_scan_kind() -> None:
    assert ScanKind.of("range") is ScanKind.RANGE and ScanKind.of(ScanKind.TEXTURE) is ScanKind.TEXTURE


def test_drop_paths_must_stay_inside_the_folder(tmp_path: Path) -> None:
    assert dropfolder.resolve(tmp_path, "a/b.exr") == tmp_path / "a" / "b.exr"
    for bad in ("", "/etc/passwd", "../x.exr", "a/../../x.exr", "a\\b.exr"):
        with pytest.raises(ValueError):
            dropfolder.resolve(tmp_path, bad)


def test_wait_for_file_and_check_exr(tmp_path: Path) -> None:
    path = tmp_path / "x.exr"
    assert not dropfolder.wait_for_file(path, timeout=0.05, settle=0.0)
    OpenEXR.File({}, {"r": np.zeros((3, 5), np.float32)}).write(str(path))
    assert dropfolder.wait_for_file(path, timeout=0.5, settle=0.05)
    dropfolder.check_exr(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated"):
        dropfolder.check_exr(path)
    path.write_bytes(b"not an exr at all")
    with pytest.raises(ValueError, match="not an OpenEXR"):
        dropfolder.check_exr(path)
