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
