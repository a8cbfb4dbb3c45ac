"""Per-column lighting (RIG.md): each carrying mode against the exact per-column radiosity solve."""

import numpy as np
import pytest

from app.acquisition import planning
from estimation.core.raycast import RayCaster
from estimation.core.rig import RigConfig, lamp_positions
from estimation.core.surface import range_to_mesh
from estimation.radiosity.column_light import (
    PatchFrame,
    column_groups,
    column_light,
    exact_column_irradiance,
    gather_terms,
)
from estimation.radiosity.formfactors import form_factors
from estimation.radiosity.patches import grid_patches
from estimation.radiosity.solve import solve_radiosity, unit_irradiance

RIG = RigConfig(n_rows=48, n_cols=48)


@pytest.fixture(scope="module")
def fold():
    """The vfold's radiosity patches with form factors and albedos (0.6 everywhere: the model world)."""
    mesh = range_to_mesh(planning.scene_range("vfold", RIG), RIG, depth_jump=0.1)
    p = grid_patches(mesh)
    f = form_factors(RayCaster(mesh.vertices, mesh.faces), p.face_patch, p.n, 64, seed=0).matrix
    # one corner per patch at its centre: the frame the exact reference is computed in
    frame = PatchFrame(p.column, np.repeat(p.centre[:, None], 4, 1).astype(np.float32),
                       np.repeat(p.normal[:, None], 4, 1).astype(np.float32),
                       np.tile(np.array([1.0, 0, 0, 0], np.float32), (p.n, 1)), p.centre.astype(np.float32),
                       p.normal.astype(np.float32))
    return p, f, frame, np.full((p.n, 3), 0.6)


def albedo_errors(fold, lamp: int) -> dict[str, float]:
    """Largest relative error of eq. 9's albedo over the lit, interreflecting patches, per mode."""
    p, f, frame, rho = fold
    pos = lamp_positions(RIG)[lamp]
    e_at = [unit_irradiance(pos[j][None], p.centre, p.normal) for j in range(RIG.n_cols)]
    exact = exact_column_irradiance(f, rho, p.column, lambda j: e_at[j], np.arange(RIG.n_cols))
    e_own = np.array([e_at[j][u] for u, j in enumerate(p.column)])
    recorded = np.zeros_like(rho)            # what the captures hold: B_v with the lamp at v's own column
    for j in range(RIG.n_cols):
        rows = p.column == j
        recorded[rows] = solve_radiosity(f, rho * e_at[j][:, None], rho, 1e-10, 2000).radiosity[rows]
    light = column_light(f, pos, 1.0, e_own, frame, 4.0, column_groups(f, p.column))
    groups = column_groups(f, p.column)
    sel = (np.diff(f.indptr) > 0) & (exact.sum(1) > 0.01 * e_own) & (e_own > 0.05 * e_own.max())
    out = {}
    for mode in ("none", "rescale", "model"):
        a, off = gather_terms(mode, f, light, rho, groups, frame)
        h = a @ recorded + off
        out[mode] = float(np.abs((e_own[sel, None] + exact[sel]) / (e_own[sel, None] + h[sel]) - 1).max())
    return out


def test_model_mode_matches_the_exact_per_column_solve_for_a_centre_lamp(fold):
    err = albedo_errors(fold, 29)
    assert err["model"] < 0.003
    assert err["none"] > 10 * err["model"]


def test_the_papers_rescaling_fails_for_a_side_lamp_where_model_mode_does_not(fold):
    err = albedo_errors(fold, 24)            # lamp at the -e_t end of the grid: its position swings most
    assert err["rescale"] > 0.03
    assert err["model"] < 0.01
    assert err["rescale"] > 5 * err["model"]
