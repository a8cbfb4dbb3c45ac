"""OpenEXR image files: float32/uint32 channels, ZIP scanlines, written atomically.

Row order: row 0 of an array is the first scanline of the file (y = 0 of the data window). refscan
images put the bottom of the object (z_min) in row 0, so in an EXR viewer, which draws y = 0 at the
top, objects appear upside down. Arrays are stored as-is, never flipped.

Channel naming: a 2-D array [H, W] under key "k" is the channel "k"; a 3-D array [H, W, 3] under key
"RGB" becomes channels R, G, B, and under any other key "k" becomes k.R, k.G, k.B.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenEXR

from app.session.atomic import atomic_path

RGB = ("R", "G", "B")
_INT32 = (-(2**31), 2**31 - 1)
_STANDARD_ATTRIBUTES = frozenset({
    "channels", "compression", "dataWindow", "displayWindow", "lineOrder", "pixelAspectRatio",
    "screenWindowCenter", "screenWindowWidth", "type", "name", "tiles", "version", "chunkCount",
})


class ExrError(ValueError):
    """An EXR file is missing, unreadable or the data cannot be stored; the message names the file."""


def _pixels(path: Path, name: str, array: np.ndarray) -> np.ndarray:
    """One channel as a C-contiguous float32 or uint32 array, or ExrError."""
    a = np.asarray(array)
    if a.dtype.kind == "f":
        a = a.astype(np.float32, copy=False)
    elif a.dtype.kind == "b" or (a.dtype.kind == "u" and a.dtype.itemsize <= 4):
        a = a.astype(np.uint32, copy=False)
    else:
        raise ExrError(f"{path}: channel {name} has dtype {a.dtype}; expected a float or unsigned "
                       "integer (stored as float32 or uint32)")
    return np.ascontiguousarray(a)


def _split(path: Path, channels: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Expand [H, W, 3] arrays into R/G/B channels and check every channel is the same [H, W]."""
    out: dict[str, np.ndarray] = {}
    for key, value in channels.items():
        a = np.asarray(value)
        if a.ndim == 3 and a.shape[2] == 3:
            names = RGB if key == "RGB" else tuple(f"{key}.{c}" for c in RGB)
            for i, name in enumerate(names):
                out[name] = _pixels(path, name, a[:, :, i])
        elif a.ndim == 2:
            out[key] = _pixels(path, key, a)
        else:
            raise ExrError(f"{path}: channel {key} has shape {a.shape}; expected (H, W) or (H, W, 3)")
    if not out:
        raise ExrError(f"{path}: no channels to write")
    shapes = {a.shape for a in out.values()}
    if len(shapes) != 1:
        raise ExrError(f"{path}: channels differ in shape {sorted(shapes)}")
    if 0 in next(iter(shapes)):
        raise ExrError(f"{path}: image is empty, shape {next(iter(shapes))}")
    return out


def _attribute(path: Path, key: str, value: object) -> object:
    """A header value in a form OpenEXR stores faithfully, or ExrError."""
    if key in _STANDARD_ATTRIBUTES:
        raise ExrError(f"{path}: header key {key} is reserved by OpenEXR")
    if isinstance(value, (bool, np.bool_)):
        return int(value)
    if isinstance(value, (int, np.integer)):
        if not _INT32[0] <= int(value) <= _INT32[1]:
            raise ExrError(f"{path}: header {key} = {value} does not fit a 32-bit int; store it as a string")
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    if isinstance(value, str):
        return value
    if isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value):
        return list(value)
    raise ExrError(f"{path}: header {key} has type {type(value).__name__}; use str, int, float or "
                   "a list of str (store structured metadata as a JSON string)")


def write_exr(path: str | Path, channels: dict[str, np.ndarray], header: dict | None = None) -> None:
    """Write channels as a ZIP-compressed scanline EXR, atomically (the old file survives a failure)."""
    path = Path(path)
    pixels = _split(path, channels)
    attrs = {k: _attribute(path, k, v) for k, v in (header or {}).items()}
    attrs["compression"] = OpenEXR.ZIP_COMPRESSION
    attrs["type"] = OpenEXR.scanlineimage
    try:
        with atomic_path(path) as tmp, OpenEXR.File(attrs, pixels) as f:
            f.write(str(tmp))
    except (RuntimeError, OSError) as e:
        raise ExrError(f"{path}: cannot be written ({_one_line(e)})") from None


def _one_line(e: BaseException) -> str:
    """An exception's message on one line."""
    text = " ".join(str(e).split())
    return text or type(e).__name__


def _group(channels: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Stack complete R/G/B triples into [H, W, 3]: R, G, B -> "RGB", k.R, k.G, k.B -> "k"."""
    out = dict(channels)
    prefixes = {name[: -len(c)] for name in channels for c in RGB if name.endswith(c)}
    for prefix in sorted(prefixes):
        if prefix and not prefix.endswith("."):
            continue
        names = [prefix + c for c in RGB]
        if all(n in channels for n in names):
            key = prefix[:-1] if prefix else "RGB"
            if key in out:
                continue
            out[key] = np.stack([channels[n] for n in names], axis=-1)
            for n in names:
                del out[n]
    return out


def read_exr(path: str | Path, separate: bool = True) -> tuple[dict[str, np.ndarray], dict]:
    """Read every channel ([H, W] each, or RGB triples stacked unless `separate`) and the user header."""
    path = Path(path)
    if not path.is_file():
        raise ExrError(f"{path}: no such file")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            header = {k: v for k, v in f.header().items() if k not in _STANDARD_ATTRIBUTES}
            channels = {name: np.ascontiguousarray(ch.pixels) for name, ch in f.channels().items()}
    except (RuntimeError, OSError, ValueError, KeyError) as e:
        raise ExrError(f"{path}: not a readable OpenEXR file ({_one_line(e)})") from None
    return (channels if separate else _group(channels)), header


def read_exr_header(path: str | Path) -> tuple[tuple[int, int], list[str], dict]:
    """Image shape (H, W), channel names and user header, without reading pixels."""
    path = Path(path)
    if not path.is_file():
        raise ExrError(f"{path}: no such file")
    try:
        hdr = OpenEXR.File(str(path), header_only=True).header()
        lo, hi = hdr["dataWindow"]
        names = [c.name for c in hdr["channels"]]
    except (RuntimeError, OSError, ValueError, KeyError, TypeError) as e:
        raise ExrError(f"{path}: not a readable OpenEXR file ({_one_line(e)})") from None
    shape = (int(hi[1]) - int(lo[1]) + 1, int(hi[0]) - int(lo[0]) + 1)
    return shape, names, {k: v for k, v in hdr.items() if k not in _STANDARD_ATTRIBUTES}

