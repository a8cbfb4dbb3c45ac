"""The sensor model."""

import numpy as np

from estimation.core.rig import SensorConfig
from sim.sensor import clipped, expose


def test_noise_off_is_exact_below_saturation_and_clips_above():
    s = SensorConfig(saturation=10.0)
    x = np.array([[0.0, 1.5, 20.0]])
    np.testing.assert_allclose(expose(x, s, None), [[0.0, 1.5, 10.0]], rtol=1e-7)
    assert clipped(expose(x, s, None), s).tolist() == [True]


def test_shot_and_read_noise_have_the_modelled_variance():
    s = SensorConfig(full_well=1e4, read_noise=0.01, saturation=100.0, bits=0)
    x = np.full((200000, 1), 4.0)
    y = expose(x, s, np.random.default_rng(0)).astype(np.float64)
    want = np.sqrt(4.0 * 100.0 / 1e4 + 0.01**2)
    assert abs(y.std() / want - 1) < 0.01
    assert abs(y.mean() - 4.0) < 3 * want / np.sqrt(len(y))


def test_quantisation_rounds_to_the_bit_depth():
    s = SensorConfig(full_well=1e12, read_noise=0.0, saturation=1.0, bits=4)
    y = expose(np.linspace(0, 1, 101)[:, None], s, np.random.default_rng(0))
    np.testing.assert_allclose(np.unique(np.round(y * 15, 4)), np.arange(16))
