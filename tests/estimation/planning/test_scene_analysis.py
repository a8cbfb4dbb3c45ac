"""Scene analysis: what a scene needs (self-shadowing, interreflection, specular signal, lamps), from geometry."""

import numpy as np

from estimation.core.observe import observation_geometry
from estimation.core.rig import RigConfig
from estimation.core.surface import range_to_mesh
from estimation.planning.classify import ModelClassConfig
from estimation.planning.scene_analysis import (
    analyse_scene,
    capture_has_signal,
    interreflection_possible,
    mesh_components,
    self_shadow_possible,
    specular_counts,
    usable_for_coverage,
)
from sim.render import Renderer
from sim.scenes import get_scene

RIG = RigConfig(n_rows=48, n_cols=48)


def scene_geometry(name):
    r = Renderer(get_scene(name), RIG).range_image()
    mesh = range_to_mesh(r, RIG)
    return mesh, observation_geometry(mesh, RIG, lamps=np.array([5, 17, 29, 41, 53]))


def test_convex_sphere_needs_no_shadow_or_interreflection_and_casts_no_ray():
    mesh, obs = scene_geometry("sphere")
    assert not self_shadow_possible(mesh)
    assert mesh_components(mesh) == 1
    inter, share, rays = interreflection_possible(mesh, obs.points, obs.normals)
    assert inter is False and share is None and rays == 0


def test_vfold_sees_itself_near_the_fold_and_not_on_its_outer_back():
    mesh, obs = scene_geometry("vfold")
    assert self_shadow_possible(mesh)
    inter, share, rays = interreflection_possible(mesh, obs.points, obs.normals, rays_per_point=32)
    assert inter and rays == 32 * len(obs.points)
    z = obs.points[:, 2]
    front = obs.normals[:, 0] > 0.3                      # the two faces of the V, facing +x
    near_fold = front & (np.abs(z - 0.15) < 0.03)
    rim = front & (np.abs(z - 0.15) > 0.09)
    back = obs.normals[:, 0] < -0.9                      # the flat back, facing -x: sees nothing
    assert share[near_fold].mean() > 0.1
    assert share[near_fold].mean() > share[rim].mean()
    assert share[back].max() == 0


def test_specular_counts_and_lamp_coverage():
    mesh, obs = scene_geometry("sphere")
    images = np.ones(obs.cls.shape + (3,))
    sensor = RIG.sensor
    usable = usable_for_coverage(obs, images, sensor)
    tboth, signal = specular_counts(obs, usable, sensor, ModelClassConfig())
    assert tboth.max() >= 2 and (signal >= tboth).all()
    images[2] = np.nan                                   # a capture with no value anywhere
    assert capture_has_signal(images, sensor).tolist() == [True, True, False, True, True]
    a = analyse_scene(mesh, obs, images, sensor, hemisphere=False)
    assert a.interreflection is None and a.lamp_usable[2] == 0
    assert a.specular_measurable(min_tboth=2).sum() <= a.specular_measurable(min_tboth=1, use_signal=True).sum()
