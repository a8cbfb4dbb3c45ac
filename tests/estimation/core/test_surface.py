"""Range image -> grid mesh and normals."""

import numpy as np
import pytest

from estimation.core.raycast import RayCaster
from estimation.core.rig import RigConfig, column_angles, row_heights
from estimation.core.surface import face_cross, range_to_mesh
from sim.render import Renderer
from sim.scenes import get_scene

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


STRAIGHT = (0.1, 5.0)   # configs/estimation.toml [photon] straight_jump (m), straight_turn_deg


def scan_meshes(scene: str, n: int):
    """A scene and the grid meshes of its scan at n x n: plain, and bridged where the scan runs on straight."""
    rig = RigConfig(n_rows=n, n_cols=n)
    sc = get_scene(scene)
    rng = Renderer(sc, rig).range_image()
    return sc, range_to_mesh(rng, rig), range_to_mesh(rng, rig, straight=STRAIGHT)


def face_geometry(mesh):
    """Areas [F], unit normals [F, 3] and centres [F, 3] of a mesh's faces."""
    cross = face_cross(mesh.vertices, mesh.faces)
    area = np.linalg.norm(cross, axis=1) / 2
    return area, cross / (2 * area[:, None]), mesh.vertices[mesh.faces].mean(axis=1)


def test_straight_runs_across_range_steps_are_bridged():
    # the built-in fold's faces pass through the rotation axis: the grid samples them so sparsely there that its
    # range steps exceed depth_jump, and the plain grid mesh holds under half of them
    _, plain, bridged = scan_meshes("vfold-glossy", 96)
    fold = np.array([-0.05, 0.0, 0.15])
    planes = np.array([[1.0, 0.0, 1.0], [1.0, 0.0, -1.0]]) / np.sqrt(2)   # the two faces, through the fold line
    true_area = 2 * 0.12 * np.sqrt(2) * 0.20

    def covered(mesh):
        area, normal, centre = face_geometry(mesh)
        on = (np.abs((centre - fold) @ planes.T) < 0.003) & (np.abs(normal @ planes.T) > 0.9)
        return area[on.any(axis=1)].sum() / true_area

    assert covered(plain) < 0.5 and covered(bridged) > 0.8     # measured 46 % and 82 %


@pytest.mark.parametrize("scene", ["vfold", "duck", "spot"])
def test_bridges_lie_on_the_true_surface_and_occlusion_edges_are_not_bridged(scene):
    # where a near surface hides a far one the far surface does not continue the near one's line
    sc, plain, bridged = scan_meshes(scene, 96)
    rows = np.concatenate([np.sort(plain.faces, axis=1), np.sort(bridged.faces, axis=1)])
    _, first, count = np.unique(rows, axis=0, return_index=True, return_counts=True)
    added = np.sort(first[(count == 1) & (first >= len(plain.faces))]) - len(plain.faces)
    area, normal, centre = (x[added] for x in face_geometry(bridged))
    caster = RayCaster(np.asarray(sc.mesh.vertices), np.asarray(sc.mesh.faces))
    dist = np.full(len(added), np.inf)
    for sign in (1.0, -1.0):
        hit = caster.first_hit(centre - sign * 0.01 * normal, sign * normal)
        dist = np.minimum(dist, np.abs(hit.t - 0.01))
    assert area.sum() > 0.003                                  # m^2: vfold 257, duck 37, spot 73 cm^2 added
    assert area[dist > 0.003].sum() < 0.01 * area.sum()        # measured 0.7 %, 0, 0.3 % more than 3 mm off
