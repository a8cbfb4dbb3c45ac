"""Error measures (estimation/core/metrics.py): the noise floor of the image error."""

import numpy as np
import pytest

from estimation.core.metrics import image_error, noise_floor
from estimation.core.noise import noise_sd
from estimation.core.rig import RigConfig

SENSOR = RigConfig().sensor


def noisy(truth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """truth [P, N, 3] radiance with the sensor model's Gaussian noise (no clipping, no quantisation)."""
    sd = noise_sd(truth * SENSOR.gain, SENSOR) / SENSOR.gain
    return truth + sd * rng.standard_normal(truth.shape)


def test_noise_floor_is_the_image_error_of_the_truth_under_the_sensors_noise():
    rng = np.random.default_rng(3)
    truth = rng.uniform(0.05, 0.4, (3, 20_000, 3)) * SENSOR.saturation / SENSOR.gain
    captured = noisy(truth, rng)
    usable = np.ones(captured.shape[:2], bool)
    drawn = image_error(captured, truth, usable)
    floor = noise_floor(captured, usable, SENSOR)
    assert floor["mean"] == pytest.approx(drawn["mean"], rel=0.02)
    assert floor["variance"] == pytest.approx(drawn["variance"], rel=0.05)
    assert floor["relative_rmse"] == pytest.approx(drawn["relative_rmse"], rel=0.02)


def test_noise_floor_skips_a_capture_without_usable_pixels():
    captured = np.full((2, 4, 3), 0.1)
    usable = np.array([[True] * 4, [False] * 4])
    floor = noise_floor(captured, usable, SENSOR)
    assert floor["per_lamp"][1] is None and floor["mean"] > 0
    assert noise_floor(captured, np.zeros((2, 4), bool), SENSOR)["mean"] is None
