"""Tests for sim/scenes.py: geometry inside the rig, ground-truth materials, normals."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import trimesh

from estimation.core.rig import RigConfig
from sim.render import Renderer
from sim.scenes import (
    GROOVE_BANDS_Z,
    GROOVE_PHASE,
    GROOVE_SECTORS,
    SCENE_NAMES,
    Scene,
    UnknownSceneError,
    _sample_bilinear,
    get_scene,
    srgb_to_linear,
)

CONVEX = ("sphere", "vase")


@functools.cache
def scene(name: str) -> Scene:
    """Build each scene once per test session."""
    return get_scene(name)


def random_hits(s: Scene, n: int = 2000, seed: int = 0):
    """Random (prim_ids, bary, points) uniformly over the mesh's triangles."""
    rng = np.random.default_rng(seed)
    prim = rng.integers(0, len(s.mesh.faces), n).astype(np.int64)
    uv = rng.random((n, 2))
    flip = uv.sum(axis=1) > 1
    uv[flip] = 1 - uv[flip]
    tri = s.mesh.triangles[prim]
    points = (1 - uv[:, :1] - uv[:, 1:]) * tri[:, 0] + uv[:, :1] * tri[:, 1] + uv[:, 1:] * tri[:, 2]
    return prim, uv, points


def centroid_material(s: Scene, faces: np.ndarray):
    """The material at the centroids of the given faces."""
    faces = np.asarray(faces, dtype=np.int64)
    return s.material(faces, np.full((len(faces), 2), 1 / 3), s.mesh.triangles_center[faces])


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_scene_fits_inside_rig_cylinder(name):
    v = scene(name).mesh.vertices
    assert np.hypot(v[:, 0], v[:, 1]).max() <= 0.15
    assert v[:, 2].min() >= 0.0
    assert v[:, 2].max() <= 0.30


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_scene_carries_its_own_name(name):
    assert scene(name).name == name


def test_unknown_scene_raises_error_listing_all_names():
    with pytest.raises(UnknownSceneError) as err:
        get_scene("teapot")
    assert str(err.value) == "unknown scene 'teapot'; choose one of: " + ", ".join(SCENE_NAMES)


def test_unknown_scene_error_is_a_value_error():
    assert issubclass(UnknownSceneError, ValueError)


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_material_outputs_have_shapes_and_are_finite_and_in_range(name):
    s = scene(name)
    prim, bary, points = random_hits(s)
    rho_d, rho_s, sigma = s.material(prim, bary, points)
    assert rho_d.shape == (len(prim), 3) and rho_s.shape == (len(prim), 3) and sigma.shape == (len(prim),)
    for a in (rho_d, rho_s, sigma):
        assert a.dtype == np.float64 and np.isfinite(a).all()
    assert (rho_d >= 0).all() and (rho_d <= 1).all() and (rho_s >= 0).all() and (rho_s <= 1).all()
    assert (sigma > 0).all()


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_material_accepts_empty_input(name):
    rho_d, rho_s, sigma = scene(name).material(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 3)))
    assert rho_d.shape == (0, 3) and rho_s.shape == (0, 3) and sigma.shape == (0,)


def test_sphere_material_accepts_hits_on_the_analytic_sphere():
    rho_d, rho_s, sigma = scene("sphere").material(np.array([-1, -1]), np.zeros((2, 2)), np.array([[0, 0, 0.25]] * 2))
    np.testing.assert_allclose(rho_d, [[0.70, 0.45, 0.30]] * 2)
    np.testing.assert_allclose(rho_s, 0.25)
    np.testing.assert_allclose(sigma, 0.12)


def test_sphere_is_given_analytically_matching_its_mesh():
    s = scene("sphere")
    centre, radius = s.sphere
    assert centre == (0.0, 0.0, 0.15) and radius == 0.10
    np.testing.assert_allclose(np.linalg.norm(s.mesh.vertices - centre, axis=1), radius, rtol=1e-9)


@pytest.mark.parametrize("name", ["vfold", "duck", "spot", "facets"])
def test_face_lookup_material_rejects_prim_ids_outside_the_mesh(name):
    with pytest.raises(ValueError):
        scene(name).material(np.array([-1]), np.zeros((1, 2)), np.zeros((1, 3)))


@pytest.mark.parametrize("name", ["sphere", "vase", "vfold", "vfold-glossy", "vgroove", "facets", "grooves"])
def test_mesh_is_watertight_with_outward_faces(name):
    mesh = scene(name).mesh
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0


def test_vase_is_convex():
    mesh = scene("vase").mesh
    assert mesh.volume == pytest.approx(mesh.convex_hull.volume, rel=0.005)


def test_vase_has_fine_faceting():
    assert len(scene("vase").mesh.faces) >= 2 * 128 * 96


def test_vase_rho_d_differs_between_at_least_four_bands():
    s = scene("vase")
    z = np.linspace(0.025, 0.275, 200)
    points = np.column_stack([np.full_like(z, 0.05), np.zeros_like(z), z])
    rho_d, _, _ = s.material(np.zeros(len(z), np.int64), np.zeros((len(z), 2)), points)
    assert len(np.unique(rho_d, axis=0)) >= 4
    assert not np.allclose(rho_d[0], rho_d[-1])


def test_vase_specular_is_uniform_grey():
    s = scene("vase")
    _, rho_s, sigma = s.material(*random_hits(s))
    np.testing.assert_allclose(rho_s, 0.2)
    np.testing.assert_allclose(sigma, 0.15)


def v_faces(s: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the upper (normal towards -z+x) and lower (+z+x) V faces of a fold prism."""
    c, n = s.mesh.triangles_center, s.mesh.face_normals
    upper = np.flatnonzero((c[:, 2] > 0.15) & (n[:, 0] > 0.1) & (n[:, 2] < -0.1))
    lower = np.flatnonzero((c[:, 2] < 0.15) & (n[:, 0] > 0.1) & (n[:, 2] > 0.1))
    return upper, lower


@pytest.mark.parametrize("name", ["vfold", "vfold-glossy"])
def test_vfold_v_faces_have_specified_albedos(name):
    s = scene(name)
    upper, lower = v_faces(s)
    np.testing.assert_allclose(centroid_material(s, upper)[0], [[0.75, 0.60, 0.45]] * len(upper))
    np.testing.assert_allclose(centroid_material(s, lower)[0], [[0.45, 0.60, 0.75]] * len(lower))


@pytest.mark.parametrize("name", ["vfold", "vfold-glossy"])
def test_vfold_v_faces_are_45_degree_planes_finely_triangulated(name):
    s = scene(name)
    for faces, normal in zip(v_faces(s), ([1, 0, -1], [1, 0, 1]), strict=True):
        assert len(faces) >= 2 * 40 * 40
        np.testing.assert_allclose(s.mesh.face_normals[faces], [np.array(normal) / np.sqrt(2)] * len(faces), atol=1e-9)


@pytest.mark.parametrize("name", ["vfold", "vfold-glossy"])
def test_vfold_other_faces_are_grey(name):
    s = scene(name)
    upper, lower = v_faces(s)
    rest = np.setdiff1d(np.arange(len(s.mesh.faces)), np.concatenate([upper, lower]))
    np.testing.assert_allclose(centroid_material(s, rest)[0], 0.5)


def test_vfold_is_diffuse_only():
    s = scene("vfold")
    assert np.all(s.material(*random_hits(s))[1] == 0)


def test_vfold_glossy_has_uniform_specular_lobe():
    s = scene("vfold-glossy")
    _, rho_s, sigma = s.material(*random_hits(s))
    np.testing.assert_allclose(rho_s, 0.3)
    np.testing.assert_allclose(sigma, 0.10)


def test_vgroove_opens_30_degrees_towards_plus_x():
    s = scene("vgroove")
    upper, lower = v_faces(s)
    n_up, n_lo = s.mesh.face_normals[upper[0]], s.mesh.face_normals[lower[0]]
    opening = np.pi - np.arccos(np.clip(n_up @ n_lo, -1, 1))
    assert np.degrees(opening) == pytest.approx(30.0)
    assert (n_up + n_lo)[0] > 0 and abs((n_up + n_lo)[2]) < 1e-9


def test_vgroove_v_faces_are_high_albedo_diffuse():
    s = scene("vgroove")
    faces = np.concatenate(v_faces(s))
    rho_d, rho_s, _ = centroid_material(s, faces)
    np.testing.assert_allclose(rho_d, 0.95)
    assert np.all(rho_s == 0)


def test_duck_beak_and_body_have_different_specular():
    s = scene("duck")
    c = s.mesh.triangles_center
    beak_tip = np.argmax(c[:, 0])  # the beak points to +x
    body = np.argmin(np.linalg.norm(c - [-0.01, 0.0, 0.07], axis=1))  # underside of the body
    rho_d, rho_s, sigma = centroid_material(s, [beak_tip, body])
    assert not np.allclose(rho_s[0], rho_s[1])
    assert rho_s[0, 0] == pytest.approx(0.6) and rho_s[1, 0] == pytest.approx(0.25)
    assert sigma[0] < sigma[1]


def test_duck_has_legs_reaching_near_the_floor():
    v = scene("duck").mesh.vertices
    assert 0.005 <= v[:, 2].min() < 0.03


def test_spot_rho_d_varies_with_the_texture():
    s = scene("spot")
    rho_d, _, _ = s.material(*random_hits(s))
    luminance = rho_d.mean(axis=1)
    assert luminance.max() > 0.8 and luminance.min() < 0.1
    assert len(np.unique(np.round(rho_d, 3), axis=0)) > 20


def test_spot_texture_lands_where_trimesh_puts_it():
    s = scene("spot")
    faces = np.random.default_rng(1).integers(0, len(s.mesh.faces), 500)
    rho_d, _, _ = centroid_material(s, faces)
    uv = s.mesh.visual.uv[s.mesh.faces[faces]].mean(axis=1)
    texel = trimesh.visual.uv_to_color(uv, s.mesh.visual.material.image)[:, :3]
    expected = 0.9 * srgb_to_linear(texel / 255.0)
    close = np.all(np.abs(rho_d - expected) < 0.05, axis=1)
    assert close.mean() > 0.9


def test_spot_vertex_normals_agree_across_uv_seams():
    s = scene("spot")
    v, n = s.mesh.vertices, s.vertex_normals()
    _, weld = np.unique(v, axis=0, return_inverse=True)
    weld = weld.ravel()
    assert len(np.unique(weld)) < len(v)  # the OBJ does split vertices at seams
    np.testing.assert_allclose(n, n[np.unique(weld, return_index=True)[1]][weld])


def test_spot_smooth_carries_spot_s_texture_onto_its_subdivided_faces():
    a, b = scene("spot"), scene("spot-smooth")
    parent = np.arange(len(a.mesh.faces))
    centre = 16 * parent + 15   # two Loop levels: face f -> 16f..16f+15, the last the centre of its centre
    third = np.full((len(parent), 2), 1 / 3)
    want = a.material(parent, third, a.mesh.triangles_center)[0]
    got = b.material(centre, third, b.mesh.triangles_center[centre])[0]
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert np.median(np.linalg.norm(b.mesh.triangles_center[centre] - a.mesh.triangles_center, axis=1)) < 5e-4


def test_spot_smooth_mesh_carries_the_uvs_its_material_looks_up_like_spot():
    s = scene("spot-smooth")
    rng = np.random.default_rng(4)
    faces = rng.integers(0, len(s.mesh.faces), 2000)
    bary = rng.dirichlet(np.ones(3), len(faces))[:, 1:]
    uv = s.mesh.visual.uv[s.mesh.faces[faces]]
    hit_uv = (1 - bary.sum(1))[:, None] * uv[:, 0] + bary[:, :1] * uv[:, 1] + bary[:, 1:] * uv[:, 2]
    albedo = 0.9 * srgb_to_linear(np.asarray(s.mesh.visual.material.image, dtype=np.float64) / 255.0)
    got = s.material(faces, bary, s.mesh.triangles_center[faces])[0]
    np.testing.assert_allclose(got, _sample_bilinear(albedo, hit_uv), rtol=0, atol=1e-12)
    assert len(s.mesh.visual.uv) == len(s.mesh.vertices)


@pytest.mark.parametrize("name,lo,hi", [("spot", 3.0, 4.0), ("spot-smooth", 0.5, 1.0)])
def test_smooth_shading_stays_near_the_facets_the_range_sees(name, lo, hi):
    # median angle between the shading normal and the hit triangle's own normal at 128x128 (measured 3.46, 0.73)
    s = scene(name)
    r = Renderer(s, RigConfig(n_rows=128, n_cols=128))
    hit = r.primary.hit
    face_n = s.mesh.face_normals[r.primary.prim[hit]]
    cos = np.abs(np.einsum("ij,ij->i", r.true_normals().reshape(-1, 3)[hit], face_n))
    assert lo < np.median(np.degrees(np.arccos(np.clip(cos, -1, 1)))) < hi


def test_spot_stands_on_the_floor_centred_on_the_axis():
    lo, hi = scene("spot").mesh.bounds
    assert lo[2] == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose((lo[:2] + hi[:2]) / 2, 0.0, atol=1e-12)


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_vertex_normals_are_unit(name):
    s = scene(name)
    n = s.vertex_normals()
    assert n.shape == s.mesh.vertices.shape
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)


@pytest.mark.parametrize("name", CONVEX)
def test_vertex_normals_point_outward_on_convex_scenes(name):
    s = scene(name)
    v = s.mesh.vertices
    assert np.all(np.einsum("ij,ij->i", s.vertex_normals(), v - v.mean(axis=0)) > 0)


@pytest.mark.parametrize("name", ["duck", "spot"])
def test_vertex_normals_mostly_point_outward_on_concave_scenes(name):
    s = scene(name)
    v = s.vertex_normals()
    assert np.mean(np.einsum("ij,ij->i", v, s.mesh.vertices - s.mesh.vertices.mean(axis=0)) > 0) > 0.7


def test_vertex_normals_match_the_sphere_radial_direction():
    s = scene("sphere")
    radial = (s.mesh.vertices - s.sphere[0]) / s.sphere[1]
    assert np.einsum("ij,ij->i", s.vertex_normals(), radial).min() > 0.9999


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_convex_flag_matches_the_geometry(name):
    mesh = scene(name).mesh
    ratio = mesh.volume / mesh.convex_hull.volume
    assert scene(name).convex == (ratio > 0.995)


def crease_angles(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """Dihedral angles (degrees) of the mesh's convex and of its concave edges."""
    ang = np.degrees(mesh.face_adjacency_angles)
    convex = mesh.face_adjacency_convex
    return ang[convex], ang[~convex]


@pytest.mark.parametrize("name,sharp", [("facets", 20.0), ("grooves", 40.0)])
def test_sharp_featured_scenes_have_sharp_convex_and_concave_edges(name, sharp):
    convex, concave = crease_angles(scene(name).mesh)
    assert (convex > sharp).sum() >= 14 and (concave > sharp).sum() >= 14


def test_facets_are_few_flat_faces():
    mesh = scene("facets").mesh
    assert len(mesh.faces) < 300
    assert len(np.unique(np.round(mesh.face_normals, 9), axis=0)) > 100


def test_facets_span_3_to_30_pixels_at_128x128():
    s = scene("facets")
    r = Renderer(s, RigConfig(n_rows=128, n_cols=128))
    hit = r.primary.hit
    # one planar facet = the triangles with the same plane (a planar side quad is two triangles)
    planes = np.round(np.column_stack([s.mesh.face_normals, np.einsum("ij,ij->i", s.mesh.face_normals,
                                                                      s.mesh.triangles_center)]), 9)
    _, facet = np.unique(planes, axis=0, return_inverse=True)
    pix_facet = np.full(128 * 128, -1)
    pix_facet[hit] = facet.ravel()[r.primary.prim[hit]]
    pix_facet = pix_facet.reshape(128, 128)
    spans = []
    for f in np.unique(pix_facet[pix_facet >= 0]):
        i, j = np.nonzero(pix_facet == f)
        cols = np.unique(j)
        gaps = np.diff(np.concatenate([cols, [cols[0] + 128]]))
        spans.append((np.ptp(i) + 1, 128 - gaps.max() + 1))   # rows, columns (round the wrap)
    spans = np.array(spans)
    assert len(spans) > 80
    assert spans.min() >= 3 and spans.max() <= 30


def test_grooves_albedo_changes_abruptly_across_sector_edges():
    s = scene("grooves")
    edge = GROOVE_PHASE + 2 * np.pi / GROOVE_SECTORS * np.arange(GROOVE_SECTORS)
    both = np.concatenate([edge - 1e-7, edge + 1e-7])
    points = np.column_stack([0.1 * np.cos(both), 0.1 * np.sin(both), np.full(len(both), 0.04)])
    rho_d, _, _ = s.material(np.zeros(len(both), np.int64), np.zeros((len(both), 2)), points)
    n = GROOVE_SECTORS
    assert np.abs(rho_d[:n] - rho_d[n:]).max(axis=1).min() > 0.2


def test_grooves_albedo_changes_abruptly_across_height_bands():
    s = scene("grooves")
    z = np.concatenate([GROOVE_BANDS_Z - 1e-7, GROOVE_BANDS_Z + 1e-7])
    points = np.column_stack([np.full(len(z), 0.1), np.zeros(len(z)), z])
    rho_d, _, _ = s.material(np.zeros(len(z), np.int64), np.zeros((len(z), 2)), points)
    k = len(GROOVE_BANDS_Z)
    assert np.abs(rho_d[:k] - rho_d[k:]).max(axis=1).min() > 0.2


def test_srgb_to_linear_matches_the_standard():
    np.testing.assert_allclose(
        srgb_to_linear(np.array([0.0, 0.04045, 0.5, 1.0])), [0.0, 0.04045 / 12.92, 0.21404114, 1.0], rtol=1e-6
    )
