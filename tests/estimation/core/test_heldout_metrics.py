"""Held-out image metrics: PSNR on linear radiance and its scale-invariant form (Stanford-ORB style)."""

import math

import numpy as np

from estimation.core.metrics import channel_scale, heldout_errors, psnr


def test_psnr_of_a_known_error():
    c = np.full((100, 3), 2.0)
    assert math.isclose(psnr(c, c + 0.2, peak=2.0), 10 * math.log10(4 / 0.04))
    assert psnr(c, c, 2.0) == math.inf and psnr(c[:0], c[:0], 2.0) is None


def test_scale_invariant_psnr_ignores_a_per_channel_gain_only():
    rng = np.random.default_rng(0)
    c = rng.random((1, 500, 3)) + 0.1
    p = c * np.array([0.5, 2.0, 1.0])
    usable = np.ones((1, 500), bool)
    e = heldout_errors(c, p, usable)
    np.testing.assert_allclose(e["scale"], [2.0, 0.5, 1.0])
    assert e["si_psnr"] == math.inf and e["psnr"] < 20
    assert e["relative_rmse"] > 0.3 and e["n"] == 500
    np.testing.assert_allclose(channel_scale(c[0], np.zeros_like(c[0])), [1, 1, 1])


def test_unusable_values_are_left_out_and_an_empty_lamp_gives_none():
    c = np.ones((2, 10, 3))
    p = c.copy()
    p[0, :5] = 100.0
    usable = np.ones((2, 10), bool)
    usable[0, :5] = False
    usable[1] = False
    e = heldout_errors(c, p, usable)
    assert e["mean_abs"] == 0 and e["per_lamp"][1]["psnr"] is None
