"""The largest image this machine can work on: the memory a session needs per pixel against the memory available.

Every command that takes an image size (--rows/--cols, bench --size) checks it here before it records anything, so
a size the machine cannot hold is a one-line error instead of a MemoryError half-way through (docs/acquisition.md,
"Image size").
"""

from __future__ import annotations

import os
from pathlib import Path

from estimation.core.rig import MIN_COLS, MIN_ROWS, RigConfig

# Peak memory per pixel of the heaviest step a new session runs on this machine, rounded up. Measured 2026-12-18
# (peak RSS growth between two sizes, duck scene): `refscan simulate` ~0.4 KB/pixel (512^2 -> 1024^2), `refscan plan`
# (60 lamps' pixel classes) ~2.5 KB/pixel (128^2 -> 256^2). 4 KB leaves room for the interpreter's own ~0.2 GB and
# the estimation's per-pixel arrays of a plain method I run.
BYTES_PER_PIXEL = 4096
MEMINFO = Path("/proc/meminfo")


class ImageSizeError(ValueError):
    """An image size that is not a valid size, or that this machine's memory cannot hold."""


def available_memory() -> int:
    """Bytes of memory available to a new allocation: MemAvailable of /proc/meminfo, else physical memory."""
    try:
        for line in MEMINFO.read_text(encoding="ascii").splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def max_pixels(memory: int | None = None) -> int:
    """The most pixels (n_rows * n_cols) that fit `memory` bytes (default: what is available now)."""
    return (available_memory() if memory is None else memory) // BYTES_PER_PIXEL


def check_side(value: int | None, flag: str, minimum: int) -> None:
    """A --rows/--cols value: None (not given) or an integer >= minimum; 0 is an error, not the default."""
    if value is None:
        return
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise ImageSizeError(f"{flag} {value!r} is invalid; expected an integer >= {minimum} (0 does not mean "
                             "the default: leave the option out for the rig's size)")


def check_sides(n_rows: int | None, n_cols: int | None) -> None:
    """Both sides as given on a command line (None = the rig's own)."""
    check_side(n_rows, "--rows", MIN_ROWS)
    check_side(n_cols, "--cols", MIN_COLS)


def check_fits(rig: RigConfig, *, memory: int | None = None) -> RigConfig:
    """The rig, when an image of its size fits the machine's memory (ImageSizeError naming both figures if not)."""
    pixels = rig.n_rows * rig.n_cols
    limit = max_pixels(memory)
    if pixels > limit:
        need = pixels * BYTES_PER_PIXEL
        have = available_memory() if memory is None else memory
        raise ImageSizeError(f"image size {rig.n_rows}x{rig.n_cols} ({pixels:,} pixels) needs about "
                             f"{_gib(need)} of memory ({BYTES_PER_PIXEL} bytes per pixel); {_gib(have)} is "
                             f"available, enough for {limit:,} pixels: choose a smaller --rows/--cols")
    return rig


def _gib(n_bytes: int) -> str:
    """Bytes as GiB with one decimal."""
    return f"{n_bytes / 2**30:.1f} GiB"
