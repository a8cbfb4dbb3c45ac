"""The Mitsuba 3 renderer (optional extra refscan[mitsuba]): the refscan_rig BSDF on its own, the cross-check of
every built-in scene against refscan's renderer, and Mitsuba sessions read by every command.

Without the extra every test that needs Mitsuba is skipped, saying what is missing and how to install it; the
tests of the missing-extra error run everywhere."""

from __future__ import annotations

import importlib.util
import json
import math

import numpy as np
import pytest

from app.cli.main import main
from sim.mitsuba import runtime
from sim.mitsuba.runtime import MitsubaUnavailable, load_mitsuba
from sim.scenes import SCENE_NAMES


def _mitsuba():
    try:
        return load_mitsuba(), ""
    except MitsubaUnavailable as e:
        return None, str(e)


MI, WHY = _mitsuba()
needs_mitsuba = pytest.mark.skipif(MI is None, reason=f"Mitsuba extra not usable here: {WHY}")


# ---------------------------------------------------------------- without the extra

@pytest.fixture
def no_mitsuba(monkeypatch):
    """Pretend the mitsuba package is not installed."""
    real = importlib.util.find_spec
    monkeypatch.setattr(runtime.importlib.util, "find_spec",
                        lambda name, *a: None if name in ("mitsuba", "drjit") else real(name, *a))


def test_without_the_extra_the_error_names_the_package_and_the_install_command(no_mitsuba):
    with pytest.raises(MitsubaUnavailable) as e:
        load_mitsuba()
    msg = str(e.value)
    assert "\n" not in msg and "mitsuba" in msg
    assert 'python -m pip install "refscan[mitsuba]"' in msg and "apt-get install libllvm19" in msg


def test_simulate_with_mitsuba_without_the_extra_is_one_line_exit_2_and_writes_nothing(no_mitsuba, tmp_path, capsys):
    out = tmp_path / "s"
    rc = main(["simulate", "--scene", "sphere", "--lamps", "29", "--rows", "8", "--cols", "8", "--renderer",
               "mitsuba", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and 'pip install "refscan[mitsuba]"' in err
    assert not out.exists()


def test_the_users_llvm_path_wins(monkeypatch):
    monkeypatch.setenv(runtime.LLVM_ENV, "/opt/llvm/libLLVM.so.19.1")
    assert runtime.find_libllvm() == "/opt/llvm/libLLVM.so.19.1"


# ---------------------------------------------------------------- the BSDF on its own

def _bsdf_dict(rho_d, rho_s, sigma) -> dict:
    return {"type": "refscan_rig", "rho_d": {"type": "rgb", "value": list(rho_d)},
            "rho_s": {"type": "rgb", "value": list(rho_s)}, "sigma": float(sigma)}


def _bsdf(rho_d, rho_s, sigma):
    from sim.mitsuba.bsdf import register

    register(MI)
    return MI.load_dict(_bsdf_dict(rho_d, rho_s, sigma))


def _interactions(wi: np.ndarray):
    import drjit as dr

    si = dr.zeros(MI.SurfaceInteraction3f, len(wi))
    si.wi = MI.Vector3f(*wi.T.astype(np.float32))
    return si


@needs_mitsuba
@pytest.mark.parametrize("wi, sigma, rho_s", [
    ((0.0, 0.0, 1.0), 0.12, 0.25),      # the sphere's material, normal incidence
    ((0.6, 0.0, 0.8), 0.30, 0.5),       # broad lobe, oblique
    ((0.8, 0.3, 0.52), 0.05, 0.6),      # the duck's beak, oblique
    ((0.8, 0.3, -0.52), 0.10, 0.3),     # seen from the back side (two-sided)
])
def test_chi2_sampling_matches_the_pdf(wi, sigma, rho_s):
    from mitsuba.chi2 import BSDFAdapter, ChiSquareTest, SphericalDomain

    from sim.mitsuba.bsdf import register

    register(MI)
    w = np.asarray(wi) / np.linalg.norm(wi)
    sample, pdf = BSDFAdapter("refscan_rig", _bsdf_dict((0.7, 0.45, 0.3), (rho_s,) * 3, sigma),
                              wi=MI.ScalarVector3f(*w))
    # ires 16: the pdf is integrated over each histogram cell finely enough for lobes down to sigma = 0.05
    chi2 = ChiSquareTest(domain=SphericalDomain(), sample_func=sample, pdf_func=pdf, sample_dim=3, ires=16)
    assert chi2.run(), chi2.messages


def rig_md_eq1(wi: np.ndarray, wo: np.ndarray, rho_d, rho_s, sigma) -> np.ndarray:
    """RIG.md written out again: f cos(theta_d) = rho_d/pi cos(theta_d) + rho_s exp(-theta_r^2/2 sigma^2)/cos(theta_v),
    N = z, V = wi, L = wo; zero unless both are above the surface."""
    cos_v, cos_d = wi[:, 2], wo[:, 2]
    h = wi + wo
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    theta_r = np.arccos(np.clip(h[:, 2], -1, 1))
    val = (np.asarray(rho_d) / math.pi * cos_d[:, None]
           + np.asarray(rho_s) * (np.exp(-theta_r**2 / (2 * sigma**2)) / cos_v)[:, None])
    return np.where(((cos_v > 0) & (cos_d > 0))[:, None], val, 0.0)


def _unit(rng, n: int) -> np.ndarray:
    v = rng.standard_normal((n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


@needs_mitsuba
def test_eval_is_rig_md_eq1_at_1000_random_directions():
    rng = np.random.default_rng(7)
    n = 1000
    wi, wo = _unit(rng, n), _unit(rng, n)
    wi[:, 2], wo[:, 2] = np.abs(wi[:, 2]) + 0.02, np.abs(wo[:, 2]) + 0.02   # both above: eq. 1 is not zero
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    rho_d, rho_s, sigma = (0.7, 0.45, 0.3), (0.25, 0.3, 0.35), 0.2
    bsdf = _bsdf(rho_d, rho_s, sigma)
    got = np.asarray(bsdf.eval(MI.BSDFContext(), _interactions(wi), MI.Vector3f(*wo.T.astype(np.float32)))).T
    # the directions as Mitsuba holds them (float32), so only the formula is compared
    want = rig_md_eq1(wi.astype(np.float32).astype(np.float64), wo.astype(np.float32).astype(np.float64),
                      rho_d, rho_s, sigma)
    assert np.max(np.abs(got - want) / want) < 1e-5


@needs_mitsuba
def test_eval_is_zero_below_the_horizon():
    rng = np.random.default_rng(8)
    wi, wo = _unit(rng, 200), _unit(rng, 200)
    wi[:, 2] = np.abs(wi[:, 2])
    wo[:, 2] = -np.abs(wo[:, 2])
    got = np.asarray(_bsdf((0.7, 0.45, 0.3), (0.25,) * 3, 0.2).eval(
        MI.BSDFContext(), _interactions(wi), MI.Vector3f(*wo.T.astype(np.float32))))
    assert np.all(got == 0)


@needs_mitsuba
def test_one_sided_reflects_nothing_from_the_back_and_eq1_from_the_front():
    rng = np.random.default_rng(9)
    wi, wo = _unit(rng, 200), _unit(rng, 200)
    wi[:, 2], wo[:, 2] = np.abs(wi[:, 2]) + 0.02, np.abs(wo[:, 2]) + 0.02
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    one = MI.load_dict({**_bsdf_dict((0.7, 0.45, 0.3), (0.25,) * 3, 0.2), "two_sided": False})
    two = _bsdf((0.7, 0.45, 0.3), (0.25,) * 3, 0.2)
    back = np.array([1.0, 1.0, -1.0])

    def ev(b, a, c):
        return np.asarray(b.eval(MI.BSDFContext(), _interactions(a), MI.Vector3f(*c.T.astype(np.float32))))

    assert np.array_equal(ev(one, wi, wo), ev(two, wi, wo)) and np.all(ev(two, wi, wo) > 0)
    assert np.all(ev(one, wi * back, wo * back) == 0) and np.all(ev(two, wi * back, wo * back) > 0)
    _, weight = one.sample(MI.BSDFContext(), _interactions(wi * back), MI.Float(rng.random(200).astype(np.float32)),
                           MI.Point2f(*rng.random((2, 200)).astype(np.float32)))
    assert np.all(np.asarray(weight) == 0)


def _sample_weights(bsdf, wi, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    u = rng.random((3, n)).astype(np.float32)
    si = _interactions(np.tile(np.asarray(wi, np.float64), (n, 1)))
    _, weight = bsdf.sample(MI.BSDFContext(), si, MI.Float(u[0]), MI.Point2f(u[1], u[2]))
    return np.asarray(weight, np.float64).T


@needs_mitsuba
def test_lambert_part_has_directional_albedo_rho_d():
    rho_d = (0.7, 0.45, 0.3)
    bsdf = _bsdf(rho_d, (0.0,) * 3, 0.1)
    w = _sample_weights(bsdf, (0.6, 0.0, 0.8), 100_000, 1)
    assert np.allclose(w.mean(axis=0), rho_d, rtol=1e-5)      # cosine sampling: each weight is rho_d exactly
    # and the same by quadrature of eval over the hemisphere (midpoint rule in cos(theta) and phi)
    k = 400
    mu, phi = (np.arange(k) + 0.5) / k, 2 * np.pi * (np.arange(2 * k) + 0.5) / (2 * k)
    m, p = np.meshgrid(mu, phi, indexing="ij")
    s = np.sqrt(1 - m**2)
    wo = np.column_stack([(s * np.cos(p)).ravel(), (s * np.sin(p)).ravel(), m.ravel()])
    wi = np.tile([0.6, 0.0, 0.8], (len(wo), 1))
    f = np.asarray(bsdf.eval(MI.BSDFContext(), _interactions(wi), MI.Vector3f(*wo.T.astype(np.float32)))).T
    assert np.allclose(f.sum(axis=0) * (1 / k) * (2 * np.pi / (2 * k)), rho_d, rtol=1e-4)


def lobe_albedo_normal_incidence(sigma: float) -> float:
    """Directional albedo of rho_s = 1's lobe for V = N: 8 pi int_0^{pi/4} exp(-t^2/2 sigma^2) cos t sin t dt
    (dw_o = 4 cos(theta_h) dw_h, cos(theta_v) = 1, and wo stays above the surface while theta_h < pi/4)."""
    from scipy.integrate import quad

    val, _ = quad(lambda t: math.exp(-t * t / (2 * sigma**2)) * math.cos(t) * math.sin(t), 0, math.pi / 4,
                  epsabs=1e-13)
    return 8 * math.pi * val


@needs_mitsuba
@pytest.mark.parametrize("sigma", [0.05, 0.15, 0.4])
def test_lobe_albedo_at_normal_incidence_integrates_to_its_1d_integral(sigma):
    w = _sample_weights(_bsdf((0.0,) * 3, (1.0,) * 3, sigma), (0.0, 0.0, 1.0), 400_000, 2)[:, 0]
    want = lobe_albedo_normal_incidence(sigma)
    se = w.std() / np.sqrt(len(w))
    assert abs(w.mean() - want) < 4 * se + 1e-6 * want
    assert se < 2e-3 * want                                     # the comparison is a sharp one


@needs_mitsuba
def test_parameters_from_mesh_attributes_shade_a_lit_triangle_by_eq1():
    import drjit as dr

    from sim.mitsuba.bsdf import register

    register(MI)
    props = MI.Properties()
    props["bsdf"] = MI.load_dict({"type": "refscan_rig", **{k: {"type": "mesh_attribute", "name": f"vertex_{k}"}
                                                             for k in ("rho_d", "rho_s", "sigma")}})
    mesh = MI.Mesh("m", 3, 1, props)
    p = MI.traverse(mesh)
    p["vertex_positions"] = dr.ravel(MI.Point3f([-1, 1, 0], [-1, -1, 1], [0, 0, 0]))
    p["faces"] = dr.ravel(MI.Vector3u([0], [1], [2]))
    p.update()
    rho_d, rho_s, sigma = np.array([0.5, 0.2, 0.1]), np.array([0.3, 0.2, 0.1]), 0.2
    mesh.add_attribute("vertex_rho_d", 3, np.tile(rho_d, 3).tolist())
    mesh.add_attribute("vertex_rho_s", 3, np.tile(rho_s, 3).tolist())
    mesh.add_attribute("vertex_sigma", 1, [sigma] * 3)
    scene = MI.load_dict({"type": "scene", "m": mesh, "lamp": {"type": "point", "position": [0.0, 0.0, 2.0]}})
    sampler = MI.load_dict({"type": "independent"})
    sampler.seed(0, 2)
    ray = MI.RayDifferential3f(MI.Ray3f(MI.Point3f([0, 0], [0, 0], [1, 1]), MI.Vector3f([0, 0], [0, 0], [-1, -1])))
    got, _, _ = MI.load_dict({"type": "path", "max_depth": 2}).sample(scene, sampler, ray)
    # head-on: L = V = N, theta_r = 0, D = 2
    want = (rho_d / np.pi + rho_s) / 4.0
    assert np.allclose(np.asarray(got).T, want, rtol=1e-5)


# ---------------------------------------------------------------- the cross-check (bench --crosscheck, small)

@pytest.fixture(scope="module")
def crosscheck():
    """One small cross-check per scene, computed once for the tests below."""
    from app.quality.crosscheck import CrosscheckSettings, crosscheck_scene
    from estimation.core.rig import RigConfig

    settings = CrosscheckSettings(size=24, spp=32, ref_runs=16, ref_spp=4, blocks=3)
    cache: dict = {}

    def get(name: str) -> dict:
        if name not in cache:
            cache[name] = crosscheck_scene(name, RigConfig(), settings)
        return cache[name]

    return get, settings


@needs_mitsuba
@pytest.mark.parametrize("name", SCENE_NAMES)
def test_range_equals_refscans(crosscheck, name):
    get, s = crosscheck
    r = get(name)["range"]
    assert r["hit_by_one_only"] == 0 and r["max_m"] <= s.range_tol, r


@needs_mitsuba
@pytest.mark.parametrize("name", SCENE_NAMES)
def test_direct_light_equals_refscans(crosscheck, name):
    get, s = crosscheck
    d = get(name)["direct"]
    assert d["median_rel"] < s.direct_tol, d


@needs_mitsuba
@pytest.mark.parametrize("name", SCENE_NAMES)
def test_global_illumination_agrees_within_monte_carlo_noise(crosscheck, name):
    get, s = crosscheck
    g = get(name)["gi"]
    assert g["regions"] and g["max_abs_z"] < s.z_limit, g


@needs_mitsuba
def test_the_crosscheck_table_has_a_row_per_scene_with_its_verdict():
    from app.quality.crosscheck import CrosscheckSettings, format_crosscheck, run_crosscheck
    from estimation.core.rig import RigConfig

    result = run_crosscheck(RigConfig(), CrosscheckSettings(size=8, spp=2, ref_runs=2, ref_spp=1, blocks=1),
                            scenes=("sphere", "vfold"), speed=False)
    rows = [line for line in format_crosscheck(result).splitlines() if line.startswith(("sphere", "vfold"))]
    assert len(rows) == 2 and all(row.endswith("range/direct/gi") for row in rows), rows


@needs_mitsuba
def test_gi_without_a_tile_to_compare_is_no_pass():
    from app.quality.crosscheck import CrosscheckSettings, crosscheck_scene
    from estimation.core.rig import RigConfig

    r = crosscheck_scene("sphere", RigConfig(), CrosscheckSettings(size=8, spp=2, ref_runs=2, ref_spp=1, blocks=1,
                                                                   min_region_pixels=10**6))
    assert r["gi"]["regions"] == [] and r["pass"] == {"range": True, "direct": True, "gi": False}


def test_a_ray_through_the_vfolds_corner_edge_is_a_tie_and_one_beside_it_is_not():
    from app.quality.crosscheck import edge_ties
    from sim.scenes import get_scene

    scene = get_scene("vfold")
    corner = np.array([-0.10, 0.10, 0.185])            # on the vertical edge of its back face and an end cap
    points = np.array([[corner, corner + [0.0, -1e-4, 0.0]]])
    assert edge_ties(points, scene, 1e-6).tolist() == [[True, False]]


@needs_mitsuba
@pytest.mark.parametrize("name, kind", [("grooves", "cut"), ("vase", "cut"), ("spot-smooth", "uv"), ("spot", "uv")])
def test_textured_and_banded_scenes_reach_mitsuba_as_uv_textures_or_cut_meshes(crosscheck, name, kind):
    get, _ = crosscheck
    assert get(name)["material"] == kind


# ---------------------------------------------------------------- cutting a body of revolution at its material's edges

def test_the_grooves_material_edges_are_its_sector_angles_and_band_heights():
    from sim.mitsuba.scene import material_edges
    from sim.scenes import GROOVE_BANDS_Z, GROOVE_PHASE, GROOVE_SECTORS, get_scene

    phi, z = material_edges(get_scene("grooves"))
    np.testing.assert_allclose(phi, GROOVE_PHASE + 2 * np.pi * np.arange(GROOVE_SECTORS) / GROOVE_SECTORS, atol=1e-12)
    np.testing.assert_allclose(z, GROOVE_BANDS_Z, atol=1e-15)


def test_cutting_along_a_plane_keeps_the_faces_planes_winding_area_and_closed_mesh():
    import trimesh

    from sim.mitsuba.scene import cut_by_plane

    mesh = trimesh.creation.icosphere(subdivisions=2)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    nv, nf, parent = v, f, np.arange(len(f))
    planes = (((0.6, 0.0, 0.8), 0.1), ((0.0, 1.0, 0.0), 0.0), ((0.0, 0.0, 1.0), -0.37))
    for normal, offset in planes:
        nv, nf, parent = cut_by_plane(nv, nf, parent, np.asarray(normal), offset)
    assert len(nf) > len(f)
    tri = nv[nf]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    unit = mesh.face_normals[parent]
    assert np.all(np.einsum("ij,ij->i", cross, unit) > 0)                             # wound as the parent
    np.testing.assert_allclose(np.einsum("ijk,ik->ij", tri - v[f[parent]][:, :1], unit), 0.0, atol=1e-15)
    np.testing.assert_allclose(np.bincount(parent, 0.5 * np.linalg.norm(cross, axis=1), len(f)), mesh.area_faces,
                               rtol=1e-12)
    edges = np.sort(np.vstack([nf[:, [0, 1]], nf[:, [1, 2]], nf[:, [2, 0]]]), axis=1)
    assert set(np.unique(edges, axis=0, return_counts=True)[1]) == {2}                # closed: no T-junctions
    off_plane = np.stack([np.abs(nv[len(v):] @ np.asarray(n) - d) for n, d in planes]).min(axis=0)
    assert off_plane.max() < 1e-15                                                    # new vertices: on a plane


@needs_mitsuba
def test_a_revolution_material_that_is_not_sectors_by_bands_is_refused():
    import dataclasses

    from sim.mitsuba.scene import SceneNotSupported, build_scene
    from sim.scenes import get_scene

    scene = get_scene("grooves")

    def tilted(prim, bary, points):         # one colour edge in the plane x + z = 0.15: neither an angle nor a height
        p = np.asarray(points)
        n = len(p)
        side = p[:, 0] + p[:, 2] > 0.15
        return np.where(side[:, None], 0.8, 0.2) * np.ones((n, 3)), np.full((n, 3), 0.1), np.full(n, 0.1)

    with pytest.raises(SceneNotSupported, match="not constant on the pieces"):
        build_scene(MI, dataclasses.replace(scene, material=tilted))


# ---------------------------------------------------------------- Mitsuba sessions through every command

@needs_mitsuba
def test_a_mitsuba_session_is_read_by_info_plan_estimate_and_report(tmp_path, capsys):
    out = tmp_path / "ms"
    assert main(["simulate", "--scene", "vfold", "--lamps", "17,29,41", "--held-out", "30", "--rows", "16",
                 "--cols", "16", "--spp", "4", "--renderer", "mitsuba", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["captured"] == [17, 29, 30, 41] and info["truth"]
    assert 'renderer = "mitsuba"' in (out / "session.toml").read_text()
    assert main(["estimate", str(out), "--methods", "local", "--json"]) == 0
    assert "local" in json.loads(capsys.readouterr().out)
    assert main(["report", str(out)]) == 0
    assert (out / "report" / "report.md").is_file()
    capsys.readouterr()
    assert main(["plan", str(out), "--json"]) == 0          # last: it writes a new plan into the session
    assert "coverage" in json.dumps(json.loads(capsys.readouterr().out))
