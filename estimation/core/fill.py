"""Filling points with too few observations (seed paper 3.2): W x W window mean, then along the column."""

from __future__ import annotations

import numpy as np
from scipy.ndimage import uniform_filter

from estimation.core.states import COLUMN_INTERPOLATED, ESTIMATED, NO_SURFACE, NOT_ESTIMABLE, WINDOW_FILLED


def window_mean(values: np.ndarray, source: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean of `values` [R, C, K] over the source pixels of each W x W window (wrapping in phi); and where any."""
    m = source.astype(np.float64)
    v = np.where(source[..., None], values, 0.0)
    size = (window, window)
    count = uniform_filter(m, size=size, mode=("nearest", "wrap"))
    sums = np.stack([uniform_filter(v[..., k], size=size, mode=("nearest", "wrap")) for k in range(v.shape[-1])], -1)
    has = count > 0.5 / window**2
    return np.where(has[..., None], sums / np.where(has, count, 1.0)[..., None], 0.0), has


def column_interpolate(values: np.ndarray, source: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation along each image column from source pixels to target pixels; and which got a value."""
    out = values.copy()
    done = np.zeros_like(targets)
    rows = np.arange(values.shape[0])
    for j in np.nonzero((targets & ~source).any(axis=0) & source.any(axis=0))[0]:
        src, tgt = source[:, j], targets[:, j] & ~source[:, j]
        for k in range(values.shape[-1]):
            out[tgt, j, k] = np.interp(rows[tgt], rows[src], values[src, j, k])
        done[tgt, j] = True
    return out, done


def fill(values: np.ndarray, state: np.ndarray, surface: np.ndarray, window: int,
         placeholder: np.ndarray | float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Fill surface pixels whose state is not ESTIMATED; returns values [R, C, K] and the new states [R, C]."""
    est = (state == ESTIMATED) & surface
    need = surface & ~est
    out = np.where(est[..., None], values, 0.0)
    new_state = np.where(surface, np.where(est, ESTIMATED, NOT_ESTIMABLE), NO_SURFACE).astype(np.uint32)
    if need.any() and est.any():
        mean, has = window_mean(out, est, window)
        win = need & has
        out[win] = mean[win]
        new_state[win] = WINDOW_FILLED
        src = est | win
        out, col = column_interpolate(out, src, need & ~win)
        new_state[col & need & ~win] = COLUMN_INTERPOLATED
    rest = new_state == NOT_ESTIMABLE
    out[rest] = placeholder
    out[~surface] = np.nan
    return out, new_state


def window_mean_alike(values: np.ndarray, source: np.ndarray, normals: np.ndarray, window: int, min_cos: float
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Mean of `values` [R, C, K] over the source pixels of each W x W window (wrapping in phi) whose normal
    [R, C, 3] is within acos(min_cos) of the pixel's own (the same face of a crease); and where any."""
    half = window // 2
    n_rows = values.shape[0]
    nrm = np.nan_to_num(normals)
    acc = np.zeros(values.shape)
    count = np.zeros(values.shape[:2])
    for di in range(-half, window - half):
        for dj in range(-half, window - half):
            rows = np.clip(np.arange(n_rows) + di, 0, n_rows - 1)
            v, s, n = (np.roll(a, -dj, axis=1)[rows] for a in (values, source, nrm))
            use = s & (np.einsum("...k,...k", n, nrm) >= min_cos)
            acc += np.where(use[..., None], v, 0.0)
            count += use
    has = count > 0
    return np.where(has[..., None], acc / np.where(has, count, 1.0)[..., None], 0.0), has


def albedo_clusters(albedo: np.ndarray, source: np.ndarray, k: int, *, iterations: int = 20) -> np.ndarray:
    """Material labels [N] of every point by its albedo [N, 3]: k-means (Lloyd) on the source points' albedos,
    started from k quantiles of their brightness (deterministic), each point taking its nearest centre."""
    a = np.maximum(np.nan_to_num(np.asarray(albedo, np.float64)), 0.0)
    feats = a / np.maximum(a.sum(axis=1, keepdims=True), 1e-12)                # chromaticity
    src = feats[source]
    if len(src) == 0:
        return np.zeros(len(feats), np.int64)
    order = np.argsort(src.sum(axis=1), kind="stable")
    centres = src[order[((np.arange(k) + 0.5) / k * len(src)).astype(int)]]
    for _ in range(iterations):
        label = np.argmin(((src[:, None] - centres[None]) ** 2).sum(-1), axis=1)
        new = np.array([src[label == c].mean(axis=0) if (label == c).any() else centres[c] for c in range(k)])
        if np.allclose(new, centres):
            break
        centres = new
    return np.argmin(((feats[:, None] - centres[None]) ** 2).sum(-1), axis=1)


def material_values(values: np.ndarray, source: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per point the median of `values` [N, K] over the source points of its label (Lensch et al. 2003: one lobe
    per material); -> values [N, K], and whether its material has a source [N]."""
    out = np.full(values.shape, np.nan)
    has = np.zeros(len(values), bool)
    for c in np.unique(labels):
        members = labels == c
        src = members & source
        if src.any():
            out[members] = np.median(values[src], axis=0)
            has[members] = True
    return out, has

