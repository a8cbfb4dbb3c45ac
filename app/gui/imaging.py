"""Arrays to pictures: tone mapping of linear radiance and numpy -> QImage (rows flipped: z_min at the bottom)."""

from __future__ import annotations

import numpy as np
from PySide6.QtGui import QImage


def auto_exposure(radiance: np.ndarray, percentile: float = 99.5) -> float:
    """A scale that maps the given percentile of the positive, finite radiance to 0.9 of display white."""
    v = np.asarray(radiance, np.float32)
    v = v[np.isfinite(v) & (v > 0)]
    if v.size == 0:
        return 1.0
    top = float(np.percentile(v, percentile))
    return 0.9 / top if top > 0 else 1.0


def tone_map(radiance: np.ndarray, exposure: float) -> np.ndarray:
    """Linear RGB [H, W, 3] -> sRGB-like uint8 (gamma 2.2, clipped), NaN as black, rows as stored."""
    v = np.nan_to_num(np.asarray(radiance, np.float32) * np.float32(exposure), nan=0.0, posinf=1.0, neginf=0.0)
    return (np.clip(v, 0.0, 1.0) ** np.float32(1 / 2.2) * 255.0 + 0.5).astype(np.uint8)


def to_qimage(rgb: np.ndarray) -> QImage:
    """A uint8 [H, W, 3] (or [H, W]) image with row 0 at the bottom as a detached QImage (top row first)."""
    a = np.ascontiguousarray(np.asarray(rgb, np.uint8)[::-1])
    h, w = a.shape[:2]
    fmt = QImage.Format.Format_RGB888 if a.ndim == 3 else QImage.Format.Format_Grayscale8
    return QImage(a.data, w, h, a.strides[0], fmt).copy()
