"""What the range scan says about space: a point behind the first surface of both camera rays through it.

Every camera ray of the rig (RIG.md) is a line through the rotation axis; a point p at height z lies on the
line of column j (angle phi) and of the opposite column (phi + pi). Along each, everything in front of the
first hit is empty. A point behind the first hit of both is inside the object (or in a part no column saw):
a ray from the surface that passes such a point went through a gap in the scanned surface.
"""

from __future__ import annotations

import numpy as np

from estimation.core.rig import RigConfig


def behind_scan(points: np.ndarray, range_image: np.ndarray, rig: RigConfig, margin: float) -> np.ndarray:
    """[M] True where a point [M, 3] is more than `margin` behind the scanned surface along both camera lines.

    Points outside the scanned height range, or on a line whose camera saw nothing (NaN range), are not behind.
    """
    p = np.asarray(points, np.float64)
    n_rows, n_cols = rig.n_rows, rig.n_cols
    phi = np.arctan2(p[:, 1], p[:, 0])
    j = np.rint(phi / (2 * np.pi) * n_cols).astype(np.int64) % n_cols
    j_opp = (j + n_cols // 2) % n_cols if n_cols % 2 == 0 else \
        np.rint((phi + np.pi) / (2 * np.pi) * n_cols).astype(np.int64) % n_cols
    i = np.floor((p[:, 2] - rig.z_min) / (rig.z_max - rig.z_min) * n_rows).astype(np.int64)
    in_rows = (i >= 0) & (i < n_rows)
    ic = np.clip(i, 0, n_rows - 1)
    s = np.hypot(p[:, 0], p[:, 1])
    r = np.asarray(range_image, np.float64)
    r_here, r_opp = r[ic, j], r[ic, j_opp]
    with np.errstate(invalid="ignore"):
        behind = (s < r_here - margin) & (-s < r_opp - margin)
    return in_rows & np.nan_to_num(behind, nan=0.0).astype(bool)


def cylinder_exit(origins: np.ndarray, dirs: np.ndarray, radius: float) -> np.ndarray:
    """Distance along unit dirs [M, 3] at which rays from origins leave the infinite cylinder of `radius` about z."""
    o, d = origins[:, :2], dirs[:, :2]
    a = np.einsum("ij,ij->i", d, d)
    b = np.einsum("ij,ij->i", o, d)
    c = np.einsum("ij,ij->i", o, o) - radius**2
    disc = np.maximum(b * b - a * c, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (-b + np.sqrt(disc)) / a
    return np.where(a > 1e-12, np.maximum(t, 0.0), 0.0)
