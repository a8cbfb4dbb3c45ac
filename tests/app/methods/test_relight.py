"""Re-lighting from estimated parameters: eq. 1 at every point, shadows only darken, the views' geometry."""

from __future__ import annotations

import numpy as np
import pytest

from app.configs import rig_for
from app.methods.relight import (
    ViewSpec,
    light_marker,
    light_position,
    relight_surface,
    render_relit,
    view_scene,
)
from estimation.core.brdf import direct_radiance
from sim.render import Renderer
from sim.scenes import get_scene


@pytest.fixture(scope="module")
def surfaces():
    """Relight surfaces of the sphere and the vfold at 48 x 48 with their true parameters."""
    rig = rig_for(None, 48, 48)
    out = {}
    for name in ("sphere", "vfold"):
        r = Renderer(get_scene(name), rig)
        rho_d, rho_s, sigma = r.truth()
        out[name] = relight_surface(r.range_image(), rig, {"rho_d": rho_d, "rho_s": rho_s, "sigma": sigma})
    return out


@pytest.mark.parametrize("mode", ["front", "unwrapped"])
def test_every_point_gets_eq_1_for_the_light(surfaces, mode):
    scene = view_scene(surfaces["sphere"], ViewSpec(mode, 30.0, 64))
    light = np.array([0.3, 0.25, 0.2])
    img = render_relit(scene, light).reshape(-1, 3)[scene.pixels]
    want = direct_radiance(scene.points.astype(float), scene.normals.astype(float), scene.view.astype(float), light,
                           1.0, scene.rho_d.astype(float), scene.rho_s.astype(float), scene.sigma.astype(float))
    assert np.allclose(img, want, rtol=2e-3, atol=1e-5)
    assert (img > 0).any() and np.isfinite(img).all()


def test_shadows_only_darken_and_do_on_a_fold(surfaces):
    spec = ViewSpec("unwrapped")
    scene = view_scene(surfaces["vfold"], spec)
    darker = 0
    for u in np.linspace(0, 1, 12, endpoint=False):
        light = light_position(scene.rig, spec, u, 0.3, 0.2)   # low and close: one face shadows the other
        lit, shadowed = render_relit(scene, light), render_relit(scene, light, shadows=True)
        assert (shadowed <= lit + 1e-7).all()
        darker += int((shadowed.sum(-1) < lit.sum(-1) - 1e-6).sum())
    assert darker > 0


def test_the_front_view_sees_the_sphere_s_disc_between_the_mesh_s_top_and_bottom(surfaces):
    surface = surfaces["sphere"]
    scene = view_scene(surface, ViewSpec("front", 0.0, 64))
    rig = scene.rig
    pixel_area = (2 * rig.object_radius / 64) * ((rig.z_max - rig.z_min) / 64)
    z = surface.mesh.vertices[np.unique(surface.mesh.faces), 2]
    zs = np.linspace(z.min(), z.max(), 2001) - 0.15
    disc = np.trapezoid(2 * np.sqrt(np.clip(0.10**2 - zs**2, 0, None)), zs)    # the sphere's outline in [z0, z1]
    assert len(scene.pixels) * pixel_area == pytest.approx(disc, rel=0.03)


@pytest.mark.parametrize("spec", [ViewSpec("front", 40.0), ViewSpec("unwrapped")])
def test_a_dragged_light_is_drawn_where_it_was_dragged(spec):
    rig = rig_for(None, 32, 32)
    for u, v in [(0.1, 0.2), (0.5, 0.5), (0.9, 0.95)]:
        light = light_position(rig, spec, u, v, 0.5)
        assert np.hypot(light[0], light[1]) == pytest.approx(0.5)
        assert light_marker(rig, spec, light) == pytest.approx((u, v))


def test_a_light_behind_the_front_view_has_no_marker():
    rig = rig_for(None, 32, 32)
    assert light_marker(rig, ViewSpec("front", 0.0), np.array([-0.4, 0.0, 0.15])) is None
