"""The 3.2 fill's window means (estimation/core/fill.py)."""

import numpy as np

from estimation.core.fill import window_mean_alike


def test_window_mean_alike_takes_only_neighbours_of_the_same_face():
    values = np.zeros((6, 8, 1))
    values[:, :4] = 1.0                                   # face A on the left, face B on the right
    normals = np.zeros((6, 8, 3))
    normals[:, :4] = [1.0, 0.0, 0.0]
    normals[:, 4:] = [0.0, 1.0, 0.0]
    source = np.ones((6, 8), bool)
    source[:, 3] = False                                  # the pixels beside the crease on face A are unsure
    mean, has = window_mean_alike(values, source, normals, 5, np.cos(np.radians(10)))
    assert has[:, 3].all()
    np.testing.assert_allclose(mean[:, 3, 0], 1.0)       # from face A only, never B's 0


def test_window_mean_alike_has_nothing_without_a_same_face_source():
    normals = np.zeros((3, 4, 3))
    normals[..., 2] = 1.0
    normals[1, 1] = [1.0, 0.0, 0.0]
    source = np.ones((3, 4), bool)
    source[1, 1] = False
    _, has = window_mean_alike(np.ones((3, 4, 1)), source, normals, 3, 0.9)
    assert not has[1, 1] and has[0, 0]


def test_albedo_clusters_group_points_by_albedo_and_give_each_its_materials_median_lobe():
    from estimation.core.fill import albedo_clusters, material_values
    rng = np.random.default_rng(0)
    red = np.tile([0.6, 0.1, 0.1], (50, 1)) + 0.01 * rng.standard_normal((50, 3))
    grey = np.tile([0.3, 0.3, 0.3], (50, 1)) + 0.01 * rng.standard_normal((50, 3))
    albedo = np.vstack([red, grey])
    lobes = np.vstack([np.tile([0.5, 0.05], (50, 1)), np.tile([0.1, 0.3], (50, 1))])
    source = np.ones(100, bool)
    source[[3, 70]] = False                               # one unmeasured point of each material
    labels = albedo_clusters(albedo, source, 2)
    assert len(set(labels[:50])) == 1 and len(set(labels[50:])) == 1 and labels[0] != labels[99]
    got, has = material_values(lobes, source, labels)
    assert has.all()
    np.testing.assert_allclose(got[3], [0.5, 0.05])
    np.testing.assert_allclose(got[70], [0.1, 0.3])


def test_albedo_clusters_without_sources_put_every_point_in_one_material_without_a_value():
    from estimation.core.fill import albedo_clusters, material_values
    labels = albedo_clusters(np.ones((4, 3)), np.zeros(4, bool), 3)
    got, has = material_values(np.ones((4, 2)), np.zeros(4, bool), labels)
    assert (labels == 0).all() and not has.any() and np.isnan(got).all()
