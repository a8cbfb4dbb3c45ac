"""Parameter textures: float EXRs with the estimated values, 8-bit PNG previews, the sRGB transfer function."""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from app.session.atomic import write_bytes
from app.session.exr import write_exr

# The PNG previews of rho_s and sigma are scaled by their largest value so the map uses the 8-bit range; a map
# that is zero (or NaN) everywhere is written black with this scale instead of dividing by zero.
EMPTY_MAP_SCALE = 1.0
# Largest value of an 8-bit channel.
BYTE_MAX = 255


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """Linear [0, 1] -> sRGB-encoded [0, 1] (IEC 61966-2-1); NaN as 0, values clipped to [0, 1]."""
    x = np.clip(np.nan_to_num(np.asarray(linear, np.float64), nan=0.0), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def srgb_decode(encoded: np.ndarray) -> np.ndarray:
    """sRGB-encoded [0, 1] -> linear [0, 1] (IEC 61966-2-1), the inverse of srgb_encode."""
    x = np.asarray(encoded, np.float64)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def to_bytes(unit: np.ndarray) -> np.ndarray:
    """[0, 1] -> uint8 (rounded; NaN as 0, clipped)."""
    x = np.clip(np.nan_to_num(np.asarray(unit, np.float64), nan=0.0), 0.0, 1.0)
    return np.round(x * BYTE_MAX).astype(np.uint8)


def from_bytes(b: np.ndarray) -> np.ndarray:
    """uint8 -> [0, 1], the inverse of to_bytes up to rounding."""
    return np.asarray(b, np.float64) / BYTE_MAX


def write_png(path: Path, pixels: np.ndarray) -> None:
    """Write uint8 [H, W], [H, W, 3] or [H, W, 4] as a PNG, atomically; row 0 is the first (top) row of the file."""
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(pixels)).save(buf, format="PNG")
    write_bytes(path, buf.getvalue())


def preview_scale(values: np.ndarray) -> float:
    """The largest finite value of a map (EMPTY_MAP_SCALE when there is none above 0)."""
    finite = np.asarray(values)[np.isfinite(values)]
    top = float(finite.max()) if finite.size else 0.0
    return top if top > 0 else EMPTY_MAP_SCALE


@dataclass(frozen=True)
class TextureSet:
    """The texture files written (relative to their folder) and the scales of the rho_s and sigma previews."""

    files: tuple[str, ...]
    rho_s_png_scale: float     # rho_s.png holds sRGB(rho_s / this)
    sigma_png_scale: float     # sigma.png holds sigma / this, linear


def write_parameter_textures(folder: Path, maps: dict[str, np.ndarray], *, upright: bool = False) -> TextureSet:
    """The maps as EXR (rho_d, rho_s: R, G, B; sigma: Y; flags: uint32 'flags') and PNG previews in `folder`.

    Images are stored as params.exr stores them (row 0, the object's bottom, first). upright also writes copies
    flipped top to bottom (upright/...) for image viewers.
    """
    folder.mkdir(parents=True, exist_ok=True)
    files: list[str] = []
    s_scale, g_scale = preview_scale(maps["rho_s"]), preview_scale(maps["sigma"])
    variants = [("", lambda a: a)] + ([("upright/", lambda a: a[::-1])] if upright else [])
    for prefix, orient in variants:
        if prefix:
            (folder / prefix).mkdir(exist_ok=True)
        exrs = {"rho_d": {"RGB": maps["rho_d"]}, "rho_s": {"RGB": maps["rho_s"]}, "sigma": {"Y": maps["sigma"]},
                "flags": {"flags": maps["flags"]}}
        for name, channels in exrs.items():
            write_exr(folder / f"{prefix}{name}.exr", {k: np.ascontiguousarray(orient(v)) for k, v in channels.items()})
            files.append(f"{prefix}{name}.exr")
        pngs = {"rho_d": to_bytes(srgb_encode(maps["rho_d"])), "rho_s": to_bytes(srgb_encode(maps["rho_s"] / s_scale)),
                "sigma": to_bytes(maps["sigma"] / g_scale)}
        for name, pixels in pngs.items():
            write_png(folder / f"{prefix}{name}.png", orient(pixels))
            files.append(f"{prefix}{name}.png")
    return TextureSet(tuple(files), s_scale, g_scale)
