"""The sensor models: the texture camera's gain, shot and read noise, clipping, quantisation; the range finder's
noise along the ray."""

from __future__ import annotations

import numpy as np

from estimation.core.rig import SensorConfig


def expose(radiance: np.ndarray, sensor: SensorConfig, rng: np.random.Generator | None) -> np.ndarray:
    """Recorded values from linear radiance; rng None means noise off (gain and clipping only, no quantisation).

    Shot noise is Gaussian with variance value*saturation/full_well (Poisson in electrons), read noise
    Gaussian with sd read_noise; then clipping to [0, saturation] and, if bits > 0, rounding to
    2^bits - 1 levels of [0, saturation]. Returned as float32.
    """
    x = sensor.gain * np.asarray(radiance, np.float64)
    if rng is not None:
        shot_var = np.maximum(x, 0.0) * sensor.saturation / sensor.full_well
        x = x + rng.standard_normal(x.shape) * np.sqrt(shot_var + sensor.read_noise**2)
    x = np.clip(x, 0.0, sensor.saturation)
    if rng is not None and sensor.bits > 0:
        levels = 2**sensor.bits - 1
        x = np.round(x / sensor.saturation * levels) * (sensor.saturation / levels)
    return x.astype(np.float32)


def clipped(values: np.ndarray, sensor: SensorConfig) -> np.ndarray:
    """Mask of recorded values at (or above) saturation in any channel, [...]."""
    return np.any(np.asarray(values) >= sensor.saturation * (1 - 1e-6), axis=-1)


def range_noise(range_image: np.ndarray, sd: float, rng: np.random.Generator | None) -> np.ndarray:
    """The range image with Gaussian noise of sd metres along each ray (on r: the rays run along -e_r), float32.

    NaN (no hit) stays NaN; sd 0 or rng None returns the range unchanged.
    """
    r = np.asarray(range_image, np.float64)
    if rng is None or sd == 0:
        return r.astype(np.float32)
    return (r + sd * rng.standard_normal(r.shape)).astype(np.float32)
