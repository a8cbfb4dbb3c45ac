"""The digitizer line protocol: `<payload>*HH\\n` framing, XOR checksum, reply parsing, error codes."""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

MAX_LINE = 512


class ErrorCode(IntEnum):
    """Codes of `ERR <code> <command> <text>` replies (docs/digitizer-protocol.md)."""

    BAD_CHECKSUM = 10
    MALFORMED = 11
    UNKNOWN_COMMAND = 20
    BAD_ARGUMENT = 21
    BUSY = 30
    FAULT_PENDING = 31
    UNKNOWN_SCAN = 40
    HARDWARE_FAULT = 50
    GRABBER_FAULT = 51


# Codes that prove the command was not executed and may be sent again.
NOT_ACCEPTED = frozenset({ErrorCode.BAD_CHECKSUM, ErrorCode.MALFORMED, ErrorCode.BUSY})


class FramingError(ValueError):
    """A received line is not `<payload>*HH` with a matching checksum."""


def checksum(payload: str) -> str:
    """XOR of the payload bytes as two upper-case hex digits."""
    value = 0
    for byte in payload.encode("ascii"):
        value ^= byte
    return f"{value:02X}"


def encode(payload: str) -> bytes:
    """Frame one payload as a line."""
    if "*" in payload or "\n" in payload or "\r" in payload or not payload.isascii():
        raise ValueError(f"payload not sendable: {payload!r}")
    return f"{payload}*{checksum(payload)}\n".encode("ascii")


def decode(line: bytes) -> str:
    """Check framing and checksum of one received line (without its newline); return the payload."""
    line = line.rstrip(b"\r")
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError as exc:
        raise FramingError(f"non-ASCII bytes in {line!r}") from exc
    payload, star, given = text.rpartition("*")
    if not star or len(given) != 2:
        raise FramingError(f"no '*HH' checksum in {line!r}")
    if given.upper() != checksum(payload):
        raise FramingError(f"bad checksum in {line!r}: computed {checksum(payload)}, got {given}")
    if not payload.isprintable():
        raise FramingError(f"control characters in {line!r}")
    return payload


@dataclass(frozen=True)
class Reply:
    """One decoded reply: its keyword and the whitespace-separated rest."""

    keyword: str
    args: tuple[str, ...]
    text: str

    @classmethod
    def parse(cls, payload: str) -> Reply:
        """Split a payload into keyword and arguments."""
        keyword, _, rest = payload.partition(" ")
        return cls(keyword, tuple(rest.split()), rest)

    def int_arg(self, index: int) -> int:
        """Argument `index` as an integer (ValueError if absent or not a number)."""
        if index >= len(self.args):
            raise ValueError(f"{self.keyword} reply lacks argument {index}: {self.text!r}")
        return int(self.args[index])


@dataclass(frozen=True)
class ErrReply:
    """`ERR <code> <command> <text>`: code, the refused command's keyword (`-` if unparsed), text."""

    code: int
    command: str
    text: str

    @classmethod
    def parse(cls, reply: Reply) -> ErrReply:
        """Parse an ERR reply (ValueError if malformed)."""
        parts = reply.text.split(" ", 2)
        if len(parts) < 2:
            raise ValueError(f"malformed ERR reply {reply.text!r}")
        return cls(int(parts[0]), parts[1], parts[2] if len(parts) > 2 else "")
