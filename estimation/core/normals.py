"""Crease-aware surface normals of a range image, with a per-pixel confidence (docs/geometry.md).

Per pixel, least-squares planes are fitted to candidate neighbourhoods of the cylindrical grid's 3D points
(RIG.md; the column axis wraps around): the centred (2k+1)^2 window and its 4 quadrants and 4 halves, for every
half-width k of NormalConfig.scales, all pixels at once. The centred fit is kept, up to the largest scale whose
residual stays within the noise or within smooth_ratio times the best one-sided fit's (a smooth surface: every
window fits about as well); where it does not (a crease or a depth edge runs through the window), the one-sided
candidate that fits best wins, the largest among those that fit equally well. On a piecewise-planar surface a
pixel whose hit lies on a face so gets the face's normal next to a crease or a depth edge, and a smooth surface
keeps the centred (unbiased) fit.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

# A plane fit is degenerate when its points lie nearly on a line: the middle eigenvalue of their scatter below
# this share of the largest (a 1-pixel-wide strip, a row of points along a hole).
DEGENERATE_SPREAD = 1e-4
# A candidate fit needs this many points off the centre's grid row, and as many off its column (see candidate_fits).
OFF_LINE_POINTS = 2
# Degrees of freedom a one-sided fit needs to count as evidence of a crease against the centred quadric: with 3, a
# residual 4x below the truth happens by chance about 2 % of the time (chi^2_3 / 3 < 1/16); with 1, 20 %.
TEST_DOF = 3
# Columns "run together" where a row's step between columns is below this share of the step between rows (near the
# axis, or a cap seen edge-on): the windows are thin strips; where their fit is unsure too, the fallback is used.
AXIS_RATIO = 0.1
# Every fit's residual has this floor (m^2), so that exact planes compare as equal rather than by rounding.
RESIDUAL_FLOOR = 1e-18


@dataclass(frozen=True)
class NormalConfig:
    """Knobs of the crease-aware normal estimate (estimation/core/normals.py)."""

    scales: tuple[int, ...] = (1, 2, 3)   # window half-widths tried: 3x3, 5x5, 7x7
    min_points: int = 4                   # a candidate fit needs this many points (3 leave no residual)
    noise_sigmas: float = 3.0             # residuals within this many noise SDs (estimated per image) are noise
    noise_quantile: float = 0.1           # the image's noise: this quantile of the 5x5 centred quadric residuals
                                          # (a low one: on a faceted object most windows straddle a crease)
    smooth_ratio: float = 4.0             # the centred fit stays while its residual <= this x the best one-sided
    grow_ratio: float = 1.5               # a larger centred window is taken while its residual <= this x the last
    accept_ratio: float = 1.5             # one-sided fits within this x the best one's residual fit equally well
    agree_deg: float = 6.0                # disagreement of equally good fits at which confidence falls to 1/e
    flatness: float = 0.05                # residual / window extent at which confidence falls to 1/e
    astray_deg: float = 20.0              # a smooth fit this far from the central-difference normal went wrong
    edge_confidence: float = 0.4          # cap next to a depth edge (the surface beyond is unseen)
    low_confidence: float = 0.5           # below this a pixel is flagged NOTE_LOW_NORMAL_CONFIDENCE

    def __post_init__(self) -> None:
        if not self.scales or any(int(k) != k or k < 1 for k in self.scales) or list(self.scales) != sorted(
                set(self.scales)):
            raise ValueError(f"normals.scales = {self.scales!r}; expected increasing integers >= 1")
        if self.min_points < 4:
            raise ValueError(f"normals.min_points = {self.min_points}; expected >= 4")
        for name in ("noise_sigmas", "smooth_ratio", "grow_ratio", "accept_ratio", "agree_deg", "flatness",
                     "astray_deg"):
            if not getattr(self, name) > 0:
                raise ValueError(f"normals.{name} = {getattr(self, name)}; expected > 0")
        for name in ("edge_confidence", "low_confidence", "noise_quantile"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"normals.{name} = {getattr(self, name)}; expected 0..1")


@dataclass(frozen=True)
class SurfaceNormals:
    """The per-pixel normal estimate: unit normals facing the camera and their confidence."""

    normals: np.ndarray      # [R, C, 3] float64, NaN where no candidate fit exists
    confidence: np.ndarray   # [R, C] float64 in [0, 1], 0 where no normal
    centred: np.ndarray      # [R, C] bool: the centred fit was kept (a smooth neighbourhood)
    scale: np.ndarray        # [R, C] int64 half-width of the chosen window, 0 where none
    noise: float             # the residual taken for noise (m): noise_quantile of the 5x5 centred quadric fits

# The 9 candidates over the cells of a window (rows: di < 0, = 0, > 0; columns: dj < 0, = 0, > 0): the centred
# window, the 4 halves, the 4 quadrants. Every candidate holds the centre cell (1, 1).
_CELL_ROWS = ((0, 1, 2), (0, 1), (1, 2))
_CANDIDATES = (
    ((0, 1, 2), (0, 1, 2)),
    ((0, 1), (0, 1, 2)), ((1, 2), (0, 1, 2)), ((0, 1, 2), (0, 1)), ((0, 1, 2), (1, 2)),
    ((0, 1), (0, 1)), ((0, 1), (1, 2)), ((1, 2), (0, 1)), ((1, 2), (1, 2)),
)


def shifted(points: np.ndarray, di: int, dj: int) -> np.ndarray:
    """points[i + di, (j + dj) mod C] at [i, j] (columns wrap around the axis, rows do not: NaN beyond)."""
    out = np.roll(points, -dj, axis=1)
    if di > 0:
        out = np.concatenate([out[di:], np.full_like(out[:di], np.nan)])
    elif di < 0:
        out = np.concatenate([np.full_like(out[:(-di)], np.nan), out[:di]])
    return out


def cell_moments(points: np.ndarray, scales: tuple[int, ...]) -> np.ndarray:
    """[S, 3, 3, 10, R, C] moments (1, d, d d^T upper) of the offsets d = P(i+di, j+dj) - P(i, j) per window cell
    (sign of di, sign of dj) over the windows max(|di|, |dj|) <= k of each scale k; NaN points count for nothing."""
    n_rows, n_cols = points.shape[:2]
    kmax = max(scales)
    ring = np.zeros((kmax + 1, 3, 3, 10, n_rows, n_cols))
    for di in range(-kmax, kmax + 1):
        for dj in range(-kmax, kmax + 1):
            d = shifted(points, di, dj) - points
            ok = np.isfinite(d).all(-1)
            d = np.where(ok[..., None], d, 0.0)
            x, y, z = d[..., 0], d[..., 1], d[..., 2]
            m = ring[max(abs(di), abs(dj)), int(np.sign(di)) + 1, int(np.sign(dj)) + 1]
            m[0] += ok
            for c, v in enumerate((x, y, z, x * x, x * y, x * z, y * y, y * z, z * z), start=1):
                m[c] += v
    np.cumsum(ring, axis=0, out=ring)
    return ring[list(scales)]


def smallest_eigen(a00: np.ndarray, a01: np.ndarray, a02: np.ndarray, a11: np.ndarray, a12: np.ndarray,
                   a22: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Eigenvalues (largest, middle, smallest) and the unit eigenvector [..., 3] of the smallest of symmetric 3x3
    matrices given by their entries, in closed form (Smith 1961), vectorised."""
    q = (a00 + a11 + a22) / 3
    p1 = a01**2 + a02**2 + a12**2
    p2 = (a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2 * p1
    p = np.sqrt(p2 / 6)
    ps = np.where(p > 0, p, 1.0)
    b00, b11, b22 = (a00 - q) / ps, (a11 - q) / ps, (a22 - q) / ps
    b01, b02, b12 = a01 / ps, a02 / ps, a12 / ps
    det = b00 * (b11 * b22 - b12**2) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)
    phi = np.arccos(np.clip(det / 2, -1.0, 1.0)) / 3
    l1 = q + 2 * p * np.cos(phi)
    l3 = q + 2 * p * np.cos(phi + 2 * np.pi / 3)
    l2 = 3 * q - l1 - l3
    # the eigenvector: the longest cross product of two rows of A - l3 I
    r0, r1, r2 = (a00 - l3, a01, a02), (a01, a11 - l3, a12), (a02, a12, a22 - l3)

    def cross(u: tuple, v: tuple) -> tuple:
        return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])

    best = cross(r0, r1)
    size = best[0] ** 2 + best[1] ** 2 + best[2] ** 2
    for other in (cross(r0, r2), cross(r1, r2)):
        s2 = other[0] ** 2 + other[1] ** 2 + other[2] ** 2
        take = s2 > size
        best = tuple(np.where(take, o, b) for o, b in zip(other, best, strict=True))
        size = np.where(take, s2, size)
    norm = np.sqrt(size)
    with np.errstate(invalid="ignore", divide="ignore"):
        vec = np.stack([np.where(norm > 0, c / norm, np.nan) for c in best], -1)
    return l1, l2, np.maximum(l3, 0.0), vec


def candidate_fits(moments: np.ndarray, toward: np.ndarray, min_points: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Plane fits of the 9 candidates per scale: normals [S, 9, R, C, 3] facing `toward` [R, C, 3], the score
    sqrt(unbiased residual variance + centre distance^2) [S, 9, R, C] (inf where no fit), the extent sqrt(middle
    eigenvalue), the point counts, and whether each fit exists."""
    def cells(rows: tuple[int, ...], cols: tuple[int, ...], channel: slice | int) -> np.ndarray:
        return functools.reduce(np.add, [moments[:, a, b, channel] for a in rows for b in cols])

    cand = np.stack([cells(r, c, slice(None)) for r, c in _CANDIDATES], 1)
    # points off the centre's row and off its column: one grid row (or column) alone lies in a plane through
    # the axis (or across it) whatever the surface, so a fit needs both
    off_row = np.stack([cells(tuple(i for i in r if i != 1), c, 0) for r, c in _CANDIDATES], 1)
    off_col = np.stack([cells(r, tuple(j for j in c if j != 1), 0) for r, c in _CANDIDATES], 1)
    n = cand[:, :, 0]
    ns = np.where(n > 0, n, 1.0)
    mx, my, mz = (cand[:, :, k] / ns for k in (1, 2, 3))
    sxx, sxy, sxz, syy, syz, szz = (cand[:, :, k] / ns for k in range(4, 10))
    l1, l2, l3, vec = smallest_eigen(sxx - mx * mx, sxy - mx * my, sxz - mx * mz, syy - my * my, syz - my * mz,
                                     szz - mz * mz)
    t = np.broadcast_to(toward, vec.shape)
    flip = (vec[..., 0] * t[..., 0] + vec[..., 1] * t[..., 1] + vec[..., 2] * t[..., 2]) < 0
    vec = np.where(flip[..., None], -vec, vec)
    off = vec[..., 0] * mx + vec[..., 1] * my + vec[..., 2] * mz
    with np.errstate(invalid="ignore", divide="ignore"):
        var = l3 * n / np.maximum(n - 3, 1)
        ok = ((n >= min_points) & (l2 > DEGENERATE_SPREAD * l1) & np.isfinite(vec).all(-1)
              & (off_row >= OFF_LINE_POINTS) & (off_col >= OFF_LINE_POINTS))
    score = np.where(ok, np.sqrt(var + off**2 + RESIDUAL_FLOOR), np.inf)
    return vec, score, np.sqrt(np.maximum(l2, 0.0)), n, ok


def tangent_frames(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents t1, t2 [..., 3] with (t1, t2, normal) right-handed, for unit normals [..., 3]."""
    helper = np.where((np.abs(normal[..., 2:3]) < 0.9), [0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
    t1 = helper - np.einsum("...k,...k", helper, normal)[..., None] * normal
    t1 /= np.linalg.norm(t1, axis=-1, keepdims=True)
    return t1, np.cross(normal, t1)


def quadric_fits(points: np.ndarray, normal: np.ndarray, unit: np.ndarray, scales: tuple[int, ...]
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centred height-field quadrics w = a + b u + c v + d u^2 + e uv + f v^2 over the windows of each scale, in
    the frame (u, v, w) of the rough normal [R, C, 3] at each point, lengths in `unit` [R, C] (m): the normal at
    the point (n - b t1 - c t2, [S, R, C, 3]), the score sqrt(unbiased residual variance + a^2) in m (a: the
    point's distance from the fitted surface), inf where no fit, and whether each fit exists."""
    n_rows, n_cols = points.shape[:2]
    kmax = max(scales)
    iu = np.triu_indices(6)
    n_pairs = len(iu[0])
    ring = np.zeros((kmax + 1, n_pairs + 7, n_rows, n_cols))
    t1, t2 = tangent_frames(normal)
    inv = 1.0 / unit
    has_frame = np.isfinite(normal).all(-1)
    for di in range(-kmax, kmax + 1):
        for dj in range(-kmax, kmax + 1):
            d = shifted(points, di, dj) - points
            ok = np.isfinite(d).all(-1) & has_frame
            d = np.where(ok[..., None], d, 0.0)
            u = (d[..., 0] * t1[..., 0] + d[..., 1] * t1[..., 1] + d[..., 2] * t1[..., 2]) * inv
            v = (d[..., 0] * t2[..., 0] + d[..., 1] * t2[..., 1] + d[..., 2] * t2[..., 2]) * inv
            w = (d[..., 0] * normal[..., 0] + d[..., 1] * normal[..., 1] + d[..., 2] * normal[..., 2]) * inv
            okf = ok.astype(np.float64)
            u, v, w = np.where(ok, u, 0.0), np.where(ok, v, 0.0), np.where(ok, w, 0.0)
            mono = (okf, u, v, u * u, u * v, v * v)
            acc = ring[max(abs(di), abs(dj))]
            for k, (a, b) in enumerate(zip(iu[0], iu[1], strict=True)):
                acc[k] += mono[a] * mono[b]
            for k in range(6):
                acc[n_pairs + k] += mono[k] * w
            acc[-1] += w * w
    np.cumsum(ring, axis=0, out=ring)
    cum = np.moveaxis(ring[list(scales)], 1, -1)
    ata = np.zeros(cum.shape[:3] + (6, 6))
    ata[..., iu[0], iu[1]] = cum[..., :n_pairs]
    ata[..., iu[1], iu[0]] = cum[..., :n_pairs]
    atw = cum[..., n_pairs:-1]
    count = ata[..., 0, 0]
    ridge = 1e-9 * np.trace(ata, axis1=-2, axis2=-1)[..., None, None] * np.eye(6) + 1e-300 * np.eye(6)
    x = np.linalg.solve(ata + ridge, atw[..., None])[..., 0]
    rss = np.maximum(cum[..., -1] - np.einsum("...k,...k", x, atw), 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        var = rss / np.maximum(count - 6, 1)
        nrm = normal[None] - x[..., 1:2] * t1[None] - x[..., 2:3] * t2[None]
        nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
        ok = (count >= 7) & np.isfinite(nrm).all(-1) & np.isfinite(var)
    score = np.where(ok, np.sqrt(var + x[..., 0] ** 2 + RESIDUAL_FLOOR / unit**2) * unit, np.inf)
    return nrm, score, ok


def axis_pixels(points: np.ndarray) -> np.ndarray:
    """[R, C] pixels whose columns run together: the step to the neighbouring columns is below AXIS_RATIO of the
    rows' step (a surface point near the axis, r ~ 0, or a cap seen edge-on: the grid's windows are thin strips)."""
    def step(di: int, dj: int) -> np.ndarray:
        fwd, back = shifted(points, di, dj), shifted(points, -di, -dj)
        fwd = np.where(np.isfinite(fwd), fwd, points)
        back = np.where(np.isfinite(back), back, points)
        return fwd - back

    with np.errstate(invalid="ignore"):
        return np.linalg.norm(step(0, 1), axis=-1) < AXIS_RATIO * np.linalg.norm(step(1, 0), axis=-1)


def grid_orientation(points: np.ndarray, view: np.ndarray) -> np.ndarray:
    """[R, C, 3] the outward side of the grid surface: (dP/dj x dP/di) (central differences, one-sided at a gap)
    times the sign of r (beyond the axis the grid is mirrored), NaN where the grid gives none.

    It orients the fitted normals where the view alone cannot (a cap or a rim seen edge-on, n.V ~ 0)."""
    def diff(di: int, dj: int) -> np.ndarray:
        fwd, back = shifted(points, di, dj), shifted(points, -di, -dj)
        fwd = np.where(np.isfinite(fwd), fwd, points)
        back = np.where(np.isfinite(back), back, points)
        return fwd - back

    g = np.cross(diff(0, 1), diff(1, 0))
    r = np.einsum("...k,...k", points, view)
    g *= np.where(r < 0, -1.0, 1.0)[..., None]
    norm = np.linalg.norm(g, axis=-1, keepdims=True)
    good = np.isfinite(norm) & (norm > 0)
    return np.where(good, g / np.where(good, norm, 1.0), np.nan)


def depth_edge_pixels(range_image: np.ndarray, valid: np.ndarray, depth_jump: float) -> np.ndarray:
    """[R, C] valid pixels with an 8-neighbour that is missing or whose range differs by more than depth_jump
    (the grid mesh's occlusion test; columns wrap, rows beyond the image count as missing)."""
    r = np.where(valid, range_image, np.nan)
    out = np.zeros(valid.shape, bool)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            if di or dj:
                q = shifted(r[..., None], di, dj)[..., 0]
                with np.errstate(invalid="ignore"):
                    out |= ~(np.abs(q - r) <= depth_jump)
    return out & valid


def crease_normals(points: np.ndarray, toward: np.ndarray, edge: np.ndarray, *,
                   config: NormalConfig = NormalConfig(), fallback: np.ndarray | None = None) -> SurfaceNormals:
    """Crease-aware normals and confidence of grid points [R, C, 3] (NaN where missing), on the outward side of
    the grid (grid_orientation with `toward` [R, C, 3], the view vectors), with the depth-edge pixels `edge`
    [R, C] capped in confidence. Where the fits are ill-posed (near the axis, a part thinner than the smallest
    window, a smooth fit astray from the grid) the normal is `fallback` [R, C, 3] where finite (range_to_mesh
    passes the grid mesh's area-weighted vertex normals), else the central difference, at confidence 0."""
    cfg = config
    valid = np.isfinite(points).all(-1)
    p = np.where(valid[..., None], points, np.nan)
    view = np.broadcast_to(toward, p.shape)
    grid = grid_orientation(p, view)
    toward = np.where(np.isfinite(grid), grid, view)
    vec, score, extent, count, ok = candidate_fits(cell_moments(p, cfg.scales), toward, cfg.min_points)
    # the centred candidates are quadrics (a smooth surface fits one to third order, a crease does not), in the
    # frame of the smallest centred plane fit
    rough = np.where(ok[0, 0][..., None], vec[0, 0], np.nan)
    unit = np.where(ok[0, 0] & (extent[0, 0] > 0), extent[0, 0], 1.0)
    q_vec, q_score, q_ok = quadric_fits(p, rough, unit, cfg.scales)
    q_vec = np.where((np.einsum("...k,...k", q_vec, np.broadcast_to(toward, q_vec.shape)) < 0)[..., None],
                     -q_vec, q_vec)
    vec[:, 0], score[:, 0], ok[:, 0] = q_vec, q_score, q_ok
    first = q_score[min(1, len(cfg.scales) - 1)][valid & q_ok[min(1, len(cfg.scales) - 1)]]
    noise = float(np.quantile(first, cfg.noise_quantile)) if first.size else 0.0
    floor = cfg.noise_sigmas * noise
    # the smooth test weighs only one-sided fits with >= TEST_DOF degrees of freedom: with fewer, a low residual is
    # chance as often as not (4 points on a curved surface are nearly coplanar)
    best_one = np.where(count[:, 1:] - 3 >= TEST_DOF, score[:, 1:], np.inf).min(axis=1)     # [S, R, C]
    smooth = score[:, 0] <= np.maximum(floor, cfg.smooth_ratio * best_one)
    centred_ok = ok[:, 0] & smooth
    # the smallest window's quadric fits any three values along a row or a column exactly (a crease along the
    # grid's rows or columns leaves it no residual): it stands only where the next scale's quadric, if it has
    # one, passes the test as well, unless the pixel is beside a depth edge and no one-sided plane fits it within
    # the noise (a thin smooth part, whose larger windows take in the surface beyond)
    if len(cfg.scales) > 1:
        reach = cfg.scales[0]
        near_edge = functools.reduce(np.logical_or, [shifted(edge[..., None].astype(float), di, dj)[..., 0] > 0
                                                     for di in range(-reach, reach + 1)
                                                     for dj in range(-reach, reach + 1)])
        # (beside a silhouette of a faceted object some one-sided plane fits within the noise: no exception there)
        centred_ok[0] &= ~ok[1, 0] | smooth[1] | (near_edge & (score[0, 1:].min(axis=0) > floor))
    # a larger window only while its residual stays that of the smaller one (noise averages out; curvature grows
    # the residual as k^2 and would bias the normal)
    centred_ok[1:] &= score[1:, 0] <= cfg.grow_ratio * np.maximum(score[:-1, 0], noise)
    failed = np.cumsum(ok[:, 0] & ~centred_ok, axis=0) > 0                   # a fit at this scale or below failed
    centred_ok &= ~failed                                                      # kept up to the first that fails
    n_centred = np.where(centred_ok.any(axis=0), len(cfg.scales) - np.argmax(centred_ok[::-1], axis=0), 0)
    # the one-sided choice: the most points among the fits as good as the best one (across all scales)
    one = score[:, 1:]
    best = one.min(axis=(0, 1))
    good = one <= np.maximum(floor, cfg.accept_ratio * best)
    limit = np.maximum(floor, cfg.accept_ratio * best)
    with np.errstate(invalid="ignore"):
        key = np.where(good, count[:, 1:] + 0.5 * (1 - one / np.where(limit > 0, limit, 1.0)), -np.inf)
    flat = np.argmax(key.reshape(-1, *key.shape[2:]), axis=0)
    s_one, c_one = flat // 8, flat % 8 + 1
    s_idx = np.where(n_centred > 0, n_centred - 1, s_one)
    c_idx = np.where(n_centred > 0, 0, c_one)
    ii, jj = np.indices(valid.shape)
    normal = vec[s_idx, c_idx, ii, jj]
    chosen_score = score[s_idx, c_idx, ii, jj]
    found = valid & np.isfinite(chosen_score)
    normal = np.where(found[..., None], normal, np.nan)
    # a one-sided choice becomes the count-weighted mean of the one-sided fits of its scale that fit as well and
    # agree with it within agree_deg: a one-sided plane belongs to its window's centroid, off the pixel (on a
    # groove turned on a lathe a two-column half is half a column off in azimuth); its mirror image fits as well
    # where no crease runs between them, and the mean of the two is centred
    normal_choice = normal
    s_vec = vec[s_idx, 1:, ii, jj]                                              # [R, C, 8, 3]
    with np.errstate(invalid="ignore"):
        agree = (np.einsum("rck,rcmk->rcm", np.nan_to_num(normal), np.nan_to_num(s_vec))
                 > np.cos(np.radians(cfg.agree_deg)))
    alike = good[s_idx, :, ii, jj] & agree & (n_centred == 0)[..., None]
    weight = np.where(alike, count[s_idx, 1:, ii, jj], 0.0)
    mean = np.einsum("rcm,rcmk->rck", weight, np.nan_to_num(s_vec))
    size = np.linalg.norm(mean, axis=-1, keepdims=True)
    normal = np.where((weight.sum(-1) > 0)[..., None] & (size > 0), mean / np.where(size > 0, size, 1.0), normal)
    # confidence: the chosen fit's excess residual over the noise against its window's extent, and the largest
    # angle to the other candidates of its scale that fit as well as it does
    excess = np.maximum(chosen_score - floor, 0.0) / np.maximum(cfg.flatness * extent[s_idx, c_idx, ii, jj], 1e-300)
    same = score[s_idx, :, ii, jj]                                             # [R, C, 9]
    rival = np.isfinite(same) & (same <= np.maximum(floor, cfg.accept_ratio * chosen_score)[..., None])
    rival &= (n_centred == 0)[..., None]        # a kept centred fit: every window agreed with it
    cosang = np.einsum("rck,rcmk->rcm", np.nan_to_num(normal_choice), np.nan_to_num(vec[s_idx, :, ii, jj]))
    angle = np.degrees(np.arccos(np.clip(np.where(rival, cosang, 1.0), -1.0, 1.0))).max(axis=-1)
    fit_conf = np.exp(-(excess**2))
    conf = fit_conf * np.exp(-((angle / cfg.agree_deg) ** 2))
    # where the fits are ill-posed the fallback takes over, at confidence 0: the grid mesh's vertex normal (its
    # triangles respect the depth jumps) or, without one, the central difference away from depth edges
    has_grid = np.isfinite(grid).all(-1)
    if fallback is None:
        backup, backup_ok = grid, has_grid & ~edge
    else:
        given = np.isfinite(fallback).all(-1)
        backup, backup_ok = np.where(given[..., None], fallback, grid), given | (has_grid & ~edge)
    # no candidate fits (a part a few pixels across whose normal turns by tens of degrees from pixel to pixel,
    # the far side of a thin fin at a depth edge)
    nofit = found & (fit_conf < cfg.low_confidence)
    # a smooth fit far from the central-difference normal went wrong (a window folded over the axis; not next to
    # a depth edge, where the central difference reaches across the edge)
    with np.errstate(invalid="ignore"):
        astray = (found & ~edge & (n_centred > 0) & has_grid
                  & (np.einsum("...k,...k", normal, grid) < np.cos(np.radians(cfg.astray_deg))))
    # columns running together (near the axis, a cap seen edge-on) with an unsure fit
    near_axis = found & axis_pixels(p) & (conf < cfg.low_confidence)
    use = (nofit | astray | near_axis) & backup_ok
    normal = np.where(use[..., None], backup, normal)
    conf = np.where(use, 0.0, conf)
    conf = np.where(edge, np.minimum(conf, cfg.edge_confidence), conf)
    conf = np.where(found, np.clip(conf, 0.0, 1.0), 0.0)
    scale_px = np.asarray(cfg.scales)[s_idx]
    return SurfaceNormals(normals=normal, confidence=conf, centred=found & (n_centred > 0),
                          scale=np.where(found, scale_px, 0), noise=noise)
