"""Radiosity patches: the grid quads of the range mesh, their area, corners and the seam in phi."""

import numpy as np

from app.acquisition import planning
from estimation.core.rig import RigConfig
from estimation.core.surface import range_to_mesh
from estimation.radiosity.patches import face_anchors, grid_patches, triangle_area_normals

RIG = RigConfig(n_rows=32, n_cols=32)


def test_every_triangle_belongs_to_one_quad_whose_area_it_adds_to():
    mesh = range_to_mesh(planning.scene_range("sphere", RIG), RIG)
    p = grid_patches(mesh)
    tri_area = 0.5 * np.linalg.norm(triangle_area_normals(mesh.vertices, mesh.faces), axis=1)
    assert np.isclose(p.area.sum(), tri_area.sum())
    assert np.bincount(p.face_patch).max() <= 2 and len(p.face_patch) == len(mesh.faces)
    assert np.asarray(p.corners.sum(axis=1)).max() <= 4
    assert np.allclose(np.linalg.norm(p.normal, axis=1), 1.0)


def test_a_quad_across_the_phi_seam_is_anchored_at_the_last_column():
    n_cols = 8
    # quad (i=2, j=7): corners (2,7), (2,0), (3,0), (3,7)
    pix = np.array([[2 * n_cols + 7, 2 * n_cols + 0, 3 * n_cols + 0], [2 * n_cols + 7, 3 * n_cols + 0, 3 * n_cols + 7],
                    [1 * n_cols + 3, 1 * n_cols + 4, 2 * n_cols + 4]])
    assert face_anchors(pix, n_cols).tolist() == [2 * n_cols + 7, 2 * n_cols + 7, 1 * n_cols + 3]


def test_patch_normals_face_the_camera_side():
    mesh = range_to_mesh(planning.scene_range("sphere", RIG), RIG)
    p = grid_patches(mesh)
    outward = p.centre - np.array([0.0, 0.0, 0.15])
    assert (np.einsum("ij,ij->i", p.normal, outward) > 0).mean() > 0.99
