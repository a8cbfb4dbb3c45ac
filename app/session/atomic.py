"""Atomic, durable file writes: a temp file in the same directory, fsync, then os.replace."""

from __future__ import annotations

import contextlib
import hashlib
import os
import secrets
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

TEMP_MARKER = ".tmp-"


def temp_name(path: Path) -> Path:
    """A fresh temp path next to `path`: hidden, marked '.tmp-', keeping the suffix (.exr stays .exr)."""
    return path.with_name(f".{path.stem}{TEMP_MARKER}{secrets.token_hex(4)}{path.suffix}")


def is_temp_file(path: str | Path) -> bool:
    """True for a leftover temp file of an interrupted atomic write (readers ignore these)."""
    name = Path(path).name
    return name.startswith(".") and TEMP_MARKER in name


def fsync_file(path: str | Path) -> None:
    """Flush a written file's data to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: str | Path) -> None:
    """Flush a directory entry change (a rename) to disk; a no-op where directories cannot be opened."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temp path to write; on success it replaces `path` atomically, on failure it is removed."""
    path = Path(path)
    tmp = temp_name(path)
    try:
        yield tmp
        if not tmp.exists():
            raise FileNotFoundError(f"{tmp}: the writer produced no file")
        fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    fsync_dir(path.parent)


@contextlib.contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Yield a new temp directory next to `path` to fill; on success it is renamed to `path` (which must not exist,
    or be an empty directory), on failure it and only it is removed: `path` is never touched by a failed build."""
    path = Path(path)
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise FileExistsError(f"{path}: exists and is not an empty directory")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}{TEMP_MARKER}{secrets.token_hex(4)}")
    tmp.mkdir()
    try:
        yield tmp
        os.rename(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    fsync_dir(path.parent)


def write_bytes(path: str | Path, data: bytes) -> None:
    """Atomically replace `path` with `data`."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: str | Path, text: str) -> None:
    """Atomically replace `path` with UTF-8 `text`."""
    write_bytes(path, text.encode("utf-8"))


def append_line(path: str | Path, line: str) -> None:
    """Append one line (newline added) and flush it to disk before returning; a torn (unterminated) last line that
    an interrupted append left is finished with a newline first, so the new line never glues onto it."""
    head = "\n" if unterminated_tail(path) else ""
    with open(path, "a", encoding="utf-8") as f:
        f.write(head + line.rstrip("\n") + "\n")
        f.flush()
        os.fsync(f.fileno())


def unterminated_tail(path: str | Path) -> bytes:
    """The bytes after a file's last newline (b"" when it ends with one, is empty or does not exist)."""
    try:
        with open(path, "rb") as f:
            end = f.seek(0, os.SEEK_END)
            if end == 0 or _byte_at(f, end - 1) == b"\n":
                return b""
            f.seek(0)
            data = f.read()
    except FileNotFoundError:
        return b""
    return data[data.rfind(b"\n") + 1:]


def _byte_at(f: BinaryIO, offset: int) -> bytes:
    """The byte at `offset` of an open binary file."""
    f.seek(offset)
    return f.read(1)


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
