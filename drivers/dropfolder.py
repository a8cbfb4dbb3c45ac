"""The frame grabber's drop folder: resolve a reported relative path, wait for the file, check it is whole."""

from __future__ import annotations

import time
from pathlib import Path, PurePosixPath

import OpenEXR

POLL = 0.02


def resolve(folder: Path, relative: str) -> Path:
    """The drop-folder path of a reported relative path (ValueError if it would leave the folder)."""
    rel = PurePosixPath(relative)
    if not relative or rel.is_absolute() or ".." in rel.parts or "\\" in relative:
        raise ValueError(f"reported path {relative!r} is not a plain path inside the drop folder")
    return Path(folder) / Path(*rel.parts)


def wait_for_file(path: Path, timeout: float, settle: float) -> bool:
    """Wait until `path` exists and its size has not changed for `settle` s; False on timeout."""
    deadline = time.monotonic() + timeout
    last_size, stable_since = -1, 0.0
    while True:
        now = time.monotonic()
        try:
            size = path.stat().st_size
        except FileNotFoundError:
            size = -1
        if size >= 0:
            if size != last_size:
                last_size, stable_since = size, now
            if now - stable_since >= settle:
                return True
        if now >= deadline:
            return False
        time.sleep(POLL)


def check_exr(path: Path) -> None:
    """Read every channel of an EXR file; ValueError if it is truncated or not an EXR."""
    with path.open("rb") as fh:
        if fh.read(4) != b"\x76\x2f\x31\x01":
            raise ValueError(f"{path.name} is not an OpenEXR file")
    try:
        with OpenEXR.File(str(path)) as exr:
            channels = exr.channels()
            if not channels:
                raise ValueError(f"{path.name} has no channels")
            for channel in channels.values():
                _ = channel.pixels.shape
    except (RuntimeError, ValueError, OSError) as exc:
        raise ValueError(f"{path.name} is unreadable (truncated?): {exc}") from exc
