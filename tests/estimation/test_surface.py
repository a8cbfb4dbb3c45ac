"""Range image -> grid mesh and normals."""

import numpy as np

from estimation.rig import RigConfig, column_angles, row_heights
from estimation.surface import range_to_mesh

R, ZC = 0.1, 0.15


def sphere_range(rig):
    z = row_heights(rig)
    inside = R**2 - (z - ZC) ** 2
    r = np.where(inside > 0, np.sqrt(np.abs(inside)), np.nan)
    return np.repeat(r[:, None], rig.n_cols, axis=1)


def test_sphere_grid_normals_within_one_degree_except_poles():
    rig = RigConfig(n_rows=256, n_cols=256)
    mesh = range_to_mesh(sphere_range(rig), rig)
    pts, nrm = mesh.pixel_points(), mesh.pixel_normals()
    analytic = (pts - [0, 0, ZC]) / R
    lat = np.degrees(np.arcsin(np.clip(analytic[..., 2], -1, 1)))
    use = np.isfinite(nrm[..., 0]) & (np.abs(lat) < 80)
    ang = np.degrees(np.arccos(np.clip(np.einsum("...k,...k", nrm[use], analytic[use]), -1, 1)))
    assert use.sum() > 0.55 * rig.n_rows * rig.n_cols  # the sphere spans 2/3 of the rows
    assert ang.max() < 1.0


def test_faces_wrap_around_in_phi():
    rig = RigConfig(n_rows=8, n_cols=12)
    mesh = range_to_mesh(np.full((8, 12), 0.1), rig)
    cols = mesh.vertex_pixel[mesh.faces] % 12
    assert np.any((cols == 11).any(axis=1) & (cols == 0).any(axis=1))
    assert len(mesh.faces) == 2 * 7 * 12


def test_normals_face_outward():
    rig = RigConfig(n_rows=8, n_cols=12)
    mesh = range_to_mesh(np.full((8, 12), 0.1), rig)
    phi = column_angles(rig)[mesh.vertex_pixel % 12]
    e_r = np.stack([np.cos(phi), np.sin(phi), 0 * phi], 1)
    cos = np.einsum("ij,ij->i", mesh.normals, e_r)
    rows = mesh.vertex_pixel // 12
    inner = (rows > 0) & (rows < 7)
    np.testing.assert_allclose(cos[inner], 1.0, atol=1e-9)
    assert cos.min() > 0.99  # the first and last rows see one side of the quads only


def test_no_faces_across_depth_jumps():
    rig = RigConfig(n_rows=10, n_cols=12)
    r = np.full((10, 12), 0.1)
    r[5:] = 0.05
    mesh = range_to_mesh(r, rig, depth_jump=0.01)
    rows = mesh.vertex_pixel[mesh.faces] // 12
    assert not np.any((rows.min(axis=1) <= 4) & (rows.max(axis=1) >= 5))


def test_holes_get_no_vertex_and_spikes_no_faces():
    rig = RigConfig(n_rows=10, n_cols=12)
    r = np.full((10, 12), 0.1)
    r[3, 4] = np.nan
    r[6, 6] = 0.14  # a spike
    mesh = range_to_mesh(r, rig)
    assert mesh.pixel_vertex[3, 4] == -1
    spike = mesh.pixel_vertex[6, 6]
    assert not np.isin(spike, mesh.faces)
    assert np.isnan(mesh.pixel_normals()[6, 6]).all()
