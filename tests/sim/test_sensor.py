"""The sensor model."""

import numpy as np

from estimation.core.rig import SensorConfig
from sim.sensor import clipped, expose, range_noise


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


def test_range_noise_has_the_given_sd_and_keeps_misses():
    r = np.full((300, 300), 0.1)
    r[0, :5] = np.nan
    y = range_noise(r, 0.0002, np.random.default_rng(0)).astype(np.float64)
    assert np.isnan(y[0, :5]).all()
    d = (y - r)[np.isfinite(r)]
    assert abs(d.std() / 0.0002 - 1) < 0.01 and abs(d.mean()) < 3 * 0.0002 / np.sqrt(d.size)


def test_zero_range_noise_is_exact():
    r = np.array([[0.1, np.nan]])
    np.testing.assert_array_equal(range_noise(r, 0.0, np.random.default_rng(0)), r.astype(np.float32))
