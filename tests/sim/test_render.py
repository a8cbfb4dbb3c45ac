"""The forward simulator against closed forms (it is the ground truth of every other test)."""

import numpy as np
import pytest
import trimesh

from estimation.core.rig import RigConfig, camera_rays, lamp_positions
from sim.render import Lights, Renderer, RenderSettings, direct_light, trace_indirect
from sim.scenes import Scene, get_scene
from sim.tracer import SceneTracer

SMALL = RigConfig(n_rows=48, n_cols=48)


def sphere_closed_form(rig, lamps):
    """RIG.md's direct radiance on the analytic sphere, computed independently of the renderer."""
    (cx, cy, cz), rad = get_scene("sphere").sphere
    o, d = camera_rays(rig)
    z = o[..., 2] - cz
    r2 = rad**2 - z**2
    hit = r2 > 0
    # ray x = R_cam - t along -e_r in the column plane through the axis: first hit at distance sqrt(r2) from axis
    p = (np.sqrt(np.where(hit, r2, 0))[..., None] * -d)
    p[..., 2] = o[..., 2]
    n = (p - [cx, cy, cz]) / rad
    v = -d
    rho_d, rho_s, sigma = np.array([0.70, 0.45, 0.30]), np.array([0.25] * 3), 0.12
    out = np.zeros(p.shape)
    pos = lamp_positions(rig)
    for lamp in lamps:
        to = pos[lamp][None, :, :] - p
        dist = np.linalg.norm(to, axis=-1)
        ldir = to / dist[..., None]
        cd = np.sum(n * ldir, -1)
        cv = np.sum(n * v, -1)
        h = (ldir + v) / np.linalg.norm(ldir + v, axis=-1, keepdims=True)
        tr = np.arccos(np.clip(np.sum(n * h, -1), -1, 1))
        lit = hit & (cd > 0) & (cv > 0)
        cv = np.where(lit, cv, 1.0)
        val = (1 / dist**2)[..., None] * (rho_d / np.pi * cd[..., None]
                                          + rho_s * np.exp(-tr**2 / (2 * sigma**2))[..., None] / cv[..., None])
        out += np.where(lit[..., None], val, 0)
    return out, hit


def test_sphere_direct_render_matches_closed_form():
    rig = RigConfig(n_rows=64, n_cols=64)
    img = Renderer(get_scene("sphere"), rig).capture([5, 29, 47], RenderSettings(bounces=0))
    want, hit = sphere_closed_form(rig, [5, 29, 47])
    lit = hit & (want.sum(-1) > 1e-3)
    rel = np.abs(img[lit] - want[lit]) / want[lit]
    assert lit.sum() > 1000
    assert rel.max() < 0.005


def test_sphere_range_matches_radius():
    rig = RigConfig(n_rows=64, n_cols=64)
    scene = get_scene("sphere")
    r = Renderer(scene, rig).range_image()
    (cx, cy, cz), rad = scene.sphere
    z = rig.z_min + (np.arange(64) + 0.5) * (rig.z_max - rig.z_min) / 64
    dist = np.sqrt(r**2 + (z[:, None] - cz) ** 2)
    ok = np.isfinite(r)
    assert ok.sum() > 64 * 30
    assert np.max(np.abs(dist[ok] - rad) / rad) < 1e-6


def test_convex_sphere_full_gi_equals_direct():
    r = Renderer(get_scene("sphere"), SMALL)
    direct = r.capture([29], RenderSettings(bounces=0))
    full = r.capture([29], RenderSettings(bounces=3, spp=8))
    np.testing.assert_allclose(full, direct, rtol=1e-12, atol=0)


def test_vfold_gi_brighter_near_fold_equal_on_flat_back():
    rig = RigConfig(n_rows=64, n_cols=64)
    r = Renderer(get_scene("vfold"), rig)
    direct = r.capture([29], RenderSettings(bounces=0))
    full = r.capture([29], RenderSettings(bounces=3, spp=64, seed=3))
    lum_d, lum_f = direct.sum(-1), full.sum(-1)
    fold = slice(28, 36)  # rows around z = 0.15, column 0 faces the V
    near = (lum_f[fold, 0] / lum_d[fold, 0]).mean()
    assert near > 1.2
    back = lum_d[:, 32] > 0  # column 32 (phi = pi) sees the flat back face: nothing else is visible from it
    assert back.sum() > 20
    np.testing.assert_allclose(lum_f[back, 32], lum_d[back, 32], rtol=1e-12)


def test_indirect_error_falls_as_one_over_sqrt_spp():
    rig = RigConfig(n_rows=24, n_cols=24)
    r = Renderer(get_scene("vfold"), rig)
    ref = r.capture([29], RenderSettings(bounces=2, spp=1024, seed=100))
    mask = ref.sum(-1) > 0
    err = {}
    for spp in (4, 64):
        runs = [r.capture([29], RenderSettings(bounces=2, spp=spp, seed=s)) for s in range(3)]
        err[spp] = np.sqrt(np.mean([np.mean((x[mask] - ref[mask]) ** 2) for x in runs]))
    ratio = err[4] / err[64]  # 1/sqrt(spp) predicts 4 (a little less with the reference's own noise)
    assert 2.8 < ratio < 5.0


@pytest.mark.parametrize("bounces", [0, 1, 3, 30])
def test_closed_sphere_furnace_matches_geometric_series(bounces):
    """Inside a diffuse sphere of albedo a, a central lamp gives L = aY/(pi R^2) * sum_k a^k exactly."""
    a, rad, y = 0.8, 0.1, 1.0
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=rad)
    scene = Scene(name="furnace", description="closed sphere", mesh=mesh, sphere=((0.0, 0.0, 0.0), rad),
                  smooth_normals=True, convex=False,
                  material=lambda prim, bary, pts: (np.full((len(pts), 3), a), np.zeros((len(pts), 3)),
                                                    np.full(len(pts), 0.1)))
    tracer = SceneTracer(scene)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    hits = tracer.intersect(np.zeros((500, 3)), d)
    lights = Lights(np.zeros((500, 1, 3)), np.array([y]))
    mats = scene.material(hits.prim, hits.bary, hits.points)
    rad_img = direct_light(tracer, hits.points, hits.normals, -d, mats, lights)
    rad_img += trace_indirect(tracer, hits, -d, mats, lights, RenderSettings(bounces=bounces, spp=4))
    want = a * y / (np.pi * rad**2) * sum(a**k for k in range(bounces + 1))
    np.testing.assert_allclose(rad_img, want, rtol=1e-9)
    assert np.all(rad_img <= a * y / (np.pi * rad**2) / (1 - a))  # never more than the infinite series


def test_two_lamp_render_minus_one_lamp_is_the_other_lamp():
    r = Renderer(get_scene("vfold-glossy"), SMALL)
    s = RenderSettings(bounces=2, spp=8, seed=7)
    both, a, b = r.capture([10, 40], s), r.capture([10], s), r.capture([40], s)
    np.testing.assert_allclose(both - b, a, atol=1e-9 * both.max())


def test_same_seed_same_image_other_seed_other_noise():
    r = Renderer(get_scene("duck"), SMALL)
    s = RenderSettings(bounces=2, spp=4, seed=11)
    one, two = r.capture([29], s), r.capture([29], s)
    assert np.array_equal(one, two)
    assert not np.array_equal(one, r.capture([29], RenderSettings(bounces=2, spp=4, seed=12)))


def test_truth_maps_are_nan_off_the_object_and_finite_on_it():
    r = Renderer(get_scene("vase"), SMALL)
    rng_img = r.range_image()
    rho_d, rho_s, sigma = r.truth()
    on = np.isfinite(rng_img)
    assert np.isfinite(rho_d[on]).all() and np.isnan(rho_d[~on]).all()
    assert np.isfinite(sigma[on]).all() and (sigma[on] > 0).all()


def test_true_normals_are_unit_where_rays_hit_and_nan_where_they_miss():
    r = Renderer(get_scene("sphere"), SMALL)
    n = r.true_normals()
    hit = np.isfinite(r.range_image())
    assert n.shape == (48, 48, 3)
    np.testing.assert_allclose(np.linalg.norm(n[hit], axis=1), 1.0, rtol=1e-12)
    assert np.isnan(n[~hit]).all() and (~hit).any()


def test_sphere_true_normals_are_radial_at_the_range_points():
    rig = SMALL
    r = Renderer(get_scene("sphere"), rig)
    (cx, cy, cz), rad = get_scene("sphere").sphere
    rng = r.range_image()
    o, d = camera_rays(rig)
    p = rng[..., None] * -d
    p[..., 2] = o[..., 2]
    hit = np.isfinite(rng)
    np.testing.assert_allclose(r.true_normals()[hit], ((p - [cx, cy, cz]) / rad)[hit], atol=1e-9)


@pytest.mark.parametrize("name", ["vfold", "vgroove", "facets"])
def test_flat_faced_scenes_are_shaded_with_the_face_normal_of_the_hit(name):
    scene = get_scene(name)
    r = Renderer(scene, SMALL)
    hit = r.primary.hit
    face_n = scene.mesh.face_normals[r.primary.prim[hit]]
    n = r.true_normals().reshape(-1, 3)[hit]
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", n, face_n)), 1.0, atol=1e-12)


@pytest.mark.parametrize("name", ["vase", "grooves"])
def test_range_and_true_normals_describe_the_same_profile(name):
    # a finely sampled column: the range's slope dr/dz between rows against the normals' -n_z / n_r there
    rig = RigConfig(n_rows=3000, n_cols=4)
    r = Renderer(get_scene(name), rig)
    rng, n = r.range_image()[:, 0], r.true_normals()[:, 0]
    z = rig.z_min + (np.arange(rig.n_rows) + 0.5) * (rig.z_max - rig.z_min) / rig.n_rows
    slope = np.diff(rng) / np.diff(z)
    with np.errstate(invalid="ignore"):
        from_normals = -n[:, 2] / n[:, 0]
    mid = 0.5 * (from_normals[1:] + from_normals[:-1])
    # pairs of rows on one smooth piece: both ends exist and their normals agree (no crease between them)
    smooth = np.isfinite(slope) & np.isfinite(mid) & (np.abs(from_normals[1:] - from_normals[:-1]) < 0.05)
    assert smooth.sum() > 2000
    np.testing.assert_allclose(np.arctan(slope[smooth]), np.arctan(mid[smooth]), atol=np.radians(0.1))
