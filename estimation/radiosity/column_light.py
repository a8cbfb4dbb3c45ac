"""Per-column lighting in the radiosity gather (RIG.md: the lamps turn with the rig).

Capture p's column j was lit by lamp p standing at column j. The light patch v sends to patch u (column
j_u) was therefore emitted under the lamp at j_u, while v's pixels were recorded with the lamp at v's own
column j_v: eq. 9's sum_v F_uv B_v needs B_v^(j_u), and the captures hold B_v^(j_v). Modes:

- "none": B_v^(j_v) as recorded (the error this makes is the baseline in docs/radiosity.md).
- "rescale": the paper's relative scaling (4.2): B_v^(j_v) times r_uv = E_v(j_u) / E_v(j_v), the ratio of
  v's direct irradiance (Lambert's cosine and inverse square, eq. 10's rule applied between columns). Exact
  for v's direct light; v's own interreflected light is assumed to scale the same way.
- "model": the first two bounces are computed for the lamp at u's column from the radiosity model with the
  current albedos rho, and only what the captures hold beyond them is carried by r_uv:
      H_u = Y1_u + Z_u + sum_v F_uv r_uv (B_v - rho_v (E_v + Y1_v)),
      Y1_u = sum_v F_uv rho_v E_v(j_u),   Z_u = sum_v F_uv rho_v sum_w F_vw rho_w E_w(j_u).
  The albedos enter only through a difference (model minus capture), so their errors matter to second
  order; the remainder carried by r_uv is light that has bounced three times or more.
E_v(j) is v's direct irradiance from the lamp at column j with v's own-column shadow share (no extra rays:
a patch's shadowing is taken not to change with the column). exact_column_irradiance is the reference the
modes are measured against.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from estimation.radiosity.solve import PER_COLUMN_MODES, TINY, solve_radiosity, unit_irradiance


@dataclass(frozen=True)
class PatchFrame:
    """Where the patches are: their column and their corners, at which their direct light is evaluated."""

    column: np.ndarray          # [U] reference column
    corner_points: np.ndarray   # [U, 4, 3] float32 corner points (a missing corner repeats the first)
    corner_normals: np.ndarray  # [U, 4, 3] float32 their unit normals
    weights: np.ndarray         # [U, 4] float32 1/number of corners, 0 for a missing corner
    centre: np.ndarray          # [U, 3] float32 mean of the corners
    normal: np.ndarray          # [U, 3] float32 their mean normal, normalised


def patch_frame(column: np.ndarray, corner_mean: sp.csr_matrix, points: np.ndarray,
                normals: np.ndarray) -> PatchFrame:
    """The frame of patches whose corner means are the rows of corner_mean [U, N] (at most 4 corners each)."""
    cm = corner_mean.tocsr()
    count = np.diff(cm.indptr)
    if count.max(initial=0) > 4:
        raise ValueError("a patch has more than 4 corners")
    slot = np.arange(cm.nnz) - np.repeat(cm.indptr[:-1], count)
    rows = np.repeat(np.arange(cm.shape[0]), count)
    first = np.where(count > 0, cm.indices[np.minimum(cm.indptr[:-1], max(cm.nnz - 1, 0))], 0)
    corners = np.repeat(first[:, None], 4, axis=1)
    weights = np.zeros((cm.shape[0], 4), np.float32)
    corners[rows, slot] = cm.indices
    weights[rows, slot] = cm.data
    if len(points) == 0:
        empty = np.zeros((cm.shape[0], 4, 3), np.float32)
        return PatchFrame(column, empty, empty, weights, empty[:, 0], empty[:, 0])
    cp, cn = points[corners].astype(np.float32), normals[corners].astype(np.float32)
    centre = np.einsum("uk,ukc->uc", weights, cp)
    n = np.einsum("uk,ukc->uc", weights, cn)
    normal = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), np.float32(1e-12))
    return PatchFrame(column, cp, cn, weights, centre, normal)


def patch_unit_irradiance(frame: PatchFrame, patches: np.ndarray, lamp_pos: np.ndarray) -> np.ndarray:
    """Mean over each patch's corners of cos+(theta_d)/D^2 from a unit lamp at lamp_pos ([M, 3] or [3]) [M].

    The same corner mean as the patch's measured radiosity and irradiance (eq. 10), so the two agree also on
    a patch whose corners lie on different surfaces (a crease, a bridged depth step).
    """
    pos = np.asarray(lamp_pos, np.float32)
    d = (pos[None, None, :] if pos.ndim == 1 else pos[:, None, :]) - frame.corner_points[patches]
    d2 = np.maximum(np.einsum("mkc,mkc->mk", d, d), np.float32(TINY))
    cos = np.einsum("mkc,mkc->mk", d, frame.corner_normals[patches])
    g = np.maximum(cos, 0.0) / (d2 * np.sqrt(d2))
    return np.einsum("mk,mk->m", g, frame.weights[patches]).astype(np.float64)


@dataclass(frozen=True)
class ColumnBlock:
    """The two steps of form factors out of one column's patches, renumbered to the patches they reach."""

    column: int
    rows: np.ndarray          # patches of the column that see another patch
    first: sp.csr_matrix      # F[rows] on the patches v1 it reaches
    v1: np.ndarray
    second: sp.csr_matrix     # F[v1] on the patches w it reaches
    w: np.ndarray


@dataclass(frozen=True)
class ColumnGroups:
    """Patches with a non-empty form-factor row, grouped by column, with their two-step blocks (lamp-free)."""

    blocks: list[ColumnBlock]
    w_all: np.ndarray         # the blocks' w, concatenated
    j_all: np.ndarray         # the column of each entry of w_all
    starts: np.ndarray        # [G + 1] where each block's w begins in w_all


def local_block(f: sp.csr_matrix, rows: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """The rows of f with their columns renumbered to the sorted set of columns they use; and that set."""
    sub = f[rows]
    mark = np.zeros(f.shape[1], bool)
    mark[sub.indices] = True
    cols = np.nonzero(mark)[0]
    remap = np.cumsum(mark) - 1
    return sp.csr_matrix((sub.data, remap[sub.indices], sub.indptr), shape=(len(rows), len(cols))), cols


def column_groups(f: sp.csr_matrix, column: np.ndarray) -> ColumnGroups:
    """Group the patches that see another patch by their reference column, with their two-step blocks."""
    active = np.nonzero(np.diff(f.indptr) > 0)[0]
    order = active[np.argsort(column[active], kind="stable")]
    cols, start = np.unique(column[order], return_index=True)
    blocks = []
    for j, rows in zip(cols, np.split(order, start[1:]) if len(order) else [], strict=True):
        first, v1 = local_block(f, rows)
        second, w = local_block(f, v1)
        blocks.append(ColumnBlock(int(j), rows, first, v1, second, w))
    sizes = np.array([len(b.w) for b in blocks], np.int64)
    w_all = np.concatenate([b.w for b in blocks]) if blocks else np.zeros(0, np.int64)
    j_all = np.repeat(np.array([b.column for b in blocks], np.int64), sizes)
    return ColumnGroups(blocks, w_all, j_all, np.concatenate([[0], np.cumsum(sizes)]))


@dataclass(frozen=True)
class ColumnLight:
    """One lamp's direct light on the patches, as the gather needs it."""

    lamp_cols: np.ndarray      # [n_cols, 3] the lamp at every column
    intensity: float           # Y x gain
    e: np.ndarray              # [U] E_u: direct irradiance at the patch's own column, with shadows
    share: np.ndarray          # [U] E_u over its unshadowed value (the patch's lit share; 1 where that is 0)
    f_row: sp.csr_matrix       # [U, U] F_uv x (unshadowed) E_v(j_u) per unit share
    rescaled: sp.csr_matrix    # [U, U] F_uv x r_uv (eq. 10 between columns)
    second: np.ndarray | None  # E_w(j) for the second bounce, per entry of ColumnGroups.w_all ("model" only)


def second_bounce_light(frame: PatchFrame, groups: ColumnGroups, lamp_cols: np.ndarray, intensity: float,
                        e_patch: np.ndarray, share: np.ndarray, r_max: float) -> np.ndarray:
    """E_w(j) of every (block, w) pair of the second bounce [len(w_all)], float32.

    The patch's measured E_w carried from its column to j by the ratio of the unshadowed irradiance at its
    centre (one evaluation per pair instead of four corners: the second bounce is a small term); a patch that
    faces away from the lamp at its own column takes the centre's irradiance times its lit share.
    """
    w, j = groups.w_all, groups.j_all
    cols = lamp_cols.astype(np.float32)
    own_u = (intensity * unit_irradiance(cols[frame.column], frame.centre, frame.normal)).astype(np.float32)
    d = cols[j] - frame.centre[w]
    d2 = np.maximum(np.einsum("mc,mc->m", d, d), np.float32(TINY))
    g_at = np.float32(intensity) * np.maximum(np.einsum("mc,mc->m", d, frame.normal[w]), 0.0) / (d2 * np.sqrt(d2))
    own = own_u[w]
    lit = own > TINY
    ratio = np.clip(g_at / np.where(lit, own, 1.0), 0.0, r_max)
    return np.where(lit, e_patch[w].astype(np.float32) * ratio, g_at * share[w].astype(np.float32)).astype(np.float32)


def pair_irradiance(f: sp.csr_matrix, lamp_cols: np.ndarray, frame: PatchFrame) -> np.ndarray:
    """G_v(j_u) for every stored pair (u, v) of f: v's unit direct irradiance from the lamp at u's column [nnz]."""
    rows = np.repeat(np.arange(f.shape[0]), np.diff(f.indptr))
    return patch_unit_irradiance(frame, f.indices, lamp_cols[frame.column[rows]])


def column_light(f: sp.csr_matrix, lamp_cols: np.ndarray, intensity: float, e_patch: np.ndarray,
                 frame: PatchFrame, r_max: float, groups: ColumnGroups | None = None) -> ColumnLight:
    """The per-column terms of one lamp (positions lamp_cols, intensity Y x gain) for patches lit by e_patch.

    With groups, the second bounce's direct light E_w(j) is evaluated too (once, for every use of the lamp).
    """
    g_own = intensity * patch_unit_irradiance(frame, np.arange(len(frame.column)), lamp_cols[frame.column])
    lit = g_own > TINY
    share = np.where(lit, np.clip(e_patch / np.where(lit, g_own, 1.0), 0.0, 1.0), 1.0)
    g_row = intensity * pair_irradiance(f, lamp_cols, frame)
    v = f.indices
    ok = lit[v] & (share[v] > 0.5)
    r = np.where(ok, np.clip(g_row / np.where(ok, g_own[v], 1.0), 0.0, r_max), 1.0)
    second = None
    if groups is not None:
        second = second_bounce_light(frame, groups, lamp_cols, intensity, e_patch, share, r_max)
    return ColumnLight(lamp_cols, intensity, e_patch, share,
                       sp.csr_matrix((f.data * g_row, f.indices, f.indptr), shape=f.shape),
                       sp.csr_matrix((f.data * r, f.indices, f.indptr), shape=f.shape), second)


def second_bounce(f: sp.csr_matrix, light: ColumnLight, rho: np.ndarray, groups: ColumnGroups,
                  frame: PatchFrame) -> np.ndarray:
    """Z_u = sum_v F_uv rho_v sum_w F_vw rho_w E_w(j_u): the second bounce with the lamp at u's column [U, 3]."""
    ew_all = light.second
    if ew_all is None:
        raise ValueError("second_bounce: the lamp's ColumnLight was built without the column groups")
    z = np.zeros((f.shape[0], rho.shape[1]))
    for k, blk in enumerate(groups.blocks):
        if len(blk.w) == 0:
            continue
        ew = ew_all[groups.starts[k]:groups.starts[k + 1]]
        xv = blk.second @ (rho[blk.w] * ew[:, None])
        z[blk.rows] = blk.first @ (rho[blk.v1] * xv)
    return z


def gather_terms(mode: str, f: sp.csr_matrix, light: ColumnLight, rho: np.ndarray, groups: ColumnGroups,
                 frame: PatchFrame) -> tuple[sp.csr_matrix, np.ndarray]:
    """The gather H(B) = A @ B + offset of one lamp in a per-column mode: (A, offset [U, 3]).

    rho [U, 3] are the albedos the "model" mode computes its two bounces with (unused otherwise).
    """
    if mode not in PER_COLUMN_MODES:
        raise ValueError(f"per-column mode {mode!r} is not one of {PER_COLUMN_MODES}")
    zero = np.zeros((f.shape[0], rho.shape[1]))
    if mode == "none":
        return f, zero
    if mode == "rescale" or f.nnz == 0:
        return light.rescaled, zero
    y1 = light.f_row @ (rho * light.share[:, None])
    z = second_bounce(f, light, rho, groups, frame)
    return light.rescaled, y1 + z - light.rescaled @ (rho * (light.e[:, None] + y1))


def combined_albedo(per_lamp: np.ndarray, e: np.ndarray) -> np.ndarray:
    """One albedo per patch from the per-lamp eq. 9 values [P, U, 3], weighted by direct irradiance e [P, U]."""
    w = np.maximum(e, 0.0)[..., None]
    tot = w.sum(axis=0)
    mean = per_lamp.mean(axis=0)
    return np.where(tot > TINY, (w * per_lamp).sum(axis=0) / np.where(tot > TINY, tot, 1.0), mean)


def exact_column_irradiance(f: sp.csr_matrix, rho: np.ndarray, column: np.ndarray,
                            e_at_column: Callable[[int], np.ndarray], columns: np.ndarray) -> np.ndarray:
    """Reference for the per-column modes: H_u with every patch lit by the lamp at u's column [U, 3].

    For each column j in `columns`, e_at_column(j) [U] is every patch's direct irradiance from the lamp at
    column j; B^(j) = rho (E^(j) + F B^(j)) is solved and H_u = (F B^(j_u))_u kept for the patches of column
    j. One full solve per column: a measuring tool, not the method.
    """
    h = np.zeros((f.shape[0], rho.shape[1]))
    for j in columns:
        rows = np.nonzero(column == j)[0]
        if len(rows) == 0:
            continue
        sol = solve_radiosity(f, rho * e_at_column(int(j))[:, None], rho, tol=1e-9, max_iter=2000)
        h[rows] = f[rows] @ sol.radiosity
    return h
