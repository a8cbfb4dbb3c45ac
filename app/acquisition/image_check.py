"""Checks on an image the digitizer delivered, before it is stored: size, finite values, lit, right lamps."""

from __future__ import annotations

import json

import numpy as np


class ImageRejected(ValueError):
    """The image must not be stored; the message says why."""


def check_range(r: np.ndarray, shape: tuple[int, int]) -> None:
    """A range image of the rig's size, no infinities, not NaN (no surface) everywhere."""
    if r.shape != shape:
        raise ImageRejected(f"range image has shape {r.shape}; the rig expects {shape}")
    if np.isinf(r).any():
        raise ImageRejected(f"range image has {int(np.isinf(r).sum())} infinite pixels")
    if np.isnan(r).all():
        raise ImageRejected("range image sees no surface (NaN everywhere): is the object on the turntable?")


def check_texture(rgb: np.ndarray, shape: tuple[int, int], black_level: float, min_lit_fraction: float) -> None:
    """A texture image of the rig's size, finite everywhere, with enough pixels above black_level."""
    want = (*shape, 3)
    if rgb.shape != want:
        raise ImageRejected(f"texture image has shape {rgb.shape}; the rig expects {want}")
    bad = int((~np.isfinite(rgb)).sum())
    if bad:
        raise ImageRejected(f"texture image has {bad} non-finite values")
    lit = float((rgb.max(axis=-1) > black_level).mean())
    if lit < min_lit_fraction:
        raise ImageRejected(f"texture image is black ({100 * lit:.3g}% of pixels above {black_level:g}, "
                            f"need {100 * min_lit_fraction:.3g}%): the lamp did not light")


def check_lit_lamps(header: dict, lamp: int) -> None:
    """If the frame grabber recorded which lamps were lit (header `lamps`), it must be exactly `lamp`."""
    text = header.get("lamps")
    if text is None:
        return
    try:
        lit = sorted(int(p) for p in json.loads(text))
    except (TypeError, ValueError) as exc:
        raise ImageRejected(f"image header lamps = {text!r} is not a JSON list of lamp numbers") from exc
    if lit != [lamp]:
        raise ImageRejected(f"image was lit by lamps {lit}, expected only lamp {lamp} (stuck relay?)")
