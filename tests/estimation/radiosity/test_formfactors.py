"""Form factors by cosine rays: closed form, row sums, convergence, convexity, gap filling, storage."""

import numpy as np
import pytest

from app.acquisition import planning
from estimation.core.raycast import RayCaster
from estimation.core.rig import RigConfig
from estimation.core.surface import range_to_mesh
from estimation.radiosity.formfactors import (
    GAP,
    MISS,
    cache_key,
    fill_gaps,
    form_factors,
    from_arrays,
    strata_shape,
    to_arrays,
)
from estimation.radiosity.patches import grid_patches

# Two parallel unit squares at distance 1 (Howell's catalogue, C-11): F = 0.19982.
F_SQUARES = 0.19982


def facing_squares(n: int, gap: float = 1.0):
    """Two unit squares, each n x n patches of 2 triangles, at z = 0 (facing +z) and z = gap (facing -z)."""
    s = np.linspace(0.0, 1.0, n + 1)
    x, y = np.meshgrid(s, s, indexing="ij")
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    tris = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    quad = np.concatenate([np.arange(n * n), np.arange(n * n)])
    bottom = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    top = bottom + [0.0, 0.0, gap]
    vertices = np.vstack([bottom, top])
    faces = np.vstack([tris, tris[:, [0, 2, 1]] + len(bottom)])
    return vertices, faces, np.concatenate([quad, quad + n * n]), 2 * n * n


@pytest.fixture(scope="module")
def squares():
    v, f, fp, n_p = facing_squares(20)
    return RayCaster(v, f), fp, n_p


def square_to_square(ff, n_p: int) -> float:
    """Area-weighted F from the bottom square to the top one (all patches have the same area)."""
    half = n_p // 2
    return float(ff.matrix[:half, half:].sum() / half)


def test_parallel_unit_squares_match_the_closed_form_within_2_percent(squares):
    caster, fp, n_p = squares
    ff = form_factors(caster, fp, n_p, rays_per_patch=512, seed=1)
    assert abs(square_to_square(ff, n_p) / F_SQUARES - 1) < 0.02


def test_reciprocity_of_the_two_squares(squares):
    caster, fp, n_p = squares
    ff = form_factors(caster, fp, n_p, rays_per_patch=256, seed=2)
    half = n_p // 2
    up, down = ff.matrix[:half, half:].sum() / half, ff.matrix[half:, :half].sum() / half
    assert abs(up / down - 1) < 0.02


def test_refining_the_ray_count_converges():
    v, f, fp, n_p = facing_squares(10)
    caster = RayCaster(v, f)
    ref = form_factors(caster, fp, n_p, rays_per_patch=4096, seed=9).row_sums
    err = [np.sqrt(np.mean((form_factors(caster, fp, n_p, k, seed=3).row_sums - ref) ** 2)) for k in (16, 64, 256)]
    assert err[0] > err[1] > err[2]
    assert err[2] < 0.4 * err[0]          # 1/sqrt(16) would be 0.25: stratification does at least this well


@pytest.fixture(scope="module")
def vfold_mesh():
    rig = RigConfig(n_rows=48, n_cols=48)
    mesh = range_to_mesh(planning.scene_range("vfold", rig), rig, depth_jump=0.1)
    return mesh, grid_patches(mesh)


def test_rows_sum_to_at_most_one_and_the_fold_holds_mass(vfold_mesh):
    mesh, patches = vfold_mesh
    ff = form_factors(RayCaster(mesh.vertices, mesh.faces), patches.face_patch, patches.n, 64, seed=0)
    rows = ff.row_sums
    assert rows.max() <= 1.0 + 1e-12 and rows.min() >= 0.0
    assert ff.mass(patches.area) > 0.01 and rows.max() > 0.3
    assert ff.rays == 64 * patches.n


def test_a_convex_surface_has_no_form_factor_mass():
    rig = RigConfig(n_rows=48, n_cols=48)
    mesh = range_to_mesh(planning.scene_range("sphere", rig), rig)
    patches = grid_patches(mesh)
    ff = form_factors(RayCaster(mesh.vertices, mesh.faces), patches.face_patch, patches.n, 32, seed=0)
    assert ff.mass(patches.area) < 1e-4


def test_gap_rays_take_a_neighbouring_stratum_target():
    t = np.full((1, 4 * 4), MISS)
    t[0, 5] = GAP            # stratum (1, 1): neighbour (1, 2) hit patch 7
    t[0, 6] = 7
    t[0, 15] = GAP           # stratum (3, 3): neighbours (3, 0) wraps in phi, (2, 3), (3, 2) all missed
    out = fill_gaps(t, 4, 4, passes=2)
    assert out[0, 5] == 7 and out[0, 15] == MISS and (out != GAP).all()


def test_strata_are_the_most_square_grid():
    assert strata_shape(64) == (8, 8) and strata_shape(32) == (4, 8) and strata_shape(7) == (1, 7)


def test_stored_form_factors_round_trip_only_with_their_key(squares):
    caster, fp, n_p = squares
    ff = form_factors(caster, fp, n_p, rays_per_patch=16, seed=4)
    key = cache_key(caster.vertices, caster.faces, fp, 16, 4, 2)
    back = from_arrays(to_arrays(ff, key), key)
    assert back is not None and (back.matrix != ff.matrix).nnz == 0 and back.rays == ff.rays
    assert from_arrays(to_arrays(ff, key), cache_key(caster.vertices, caster.faces, fp, 32, 4, 2)) is None
