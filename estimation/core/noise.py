"""The texture camera's noise as a predicted standard deviation (the model sim/sensor.py draws from)."""

from __future__ import annotations

import numpy as np

from estimation.core.rig import SensorConfig


def noise_sd(value: np.ndarray, sensor: SensorConfig) -> np.ndarray:
    """Standard deviation of a recorded value: shot (value*saturation/full_well), read and quantisation noise.

    `value` is in recorded units (sensor.gain x radiance); quantisation counts as a uniform error of one
    level of 2^bits - 1 over [0, saturation] (variance q^2/12), none when bits = 0.
    """
    v = np.maximum(np.asarray(value, np.float64), 0.0)
    var = v * (sensor.saturation / sensor.full_well) + sensor.read_noise**2
    if sensor.bits > 0:
        q = sensor.saturation / (2**sensor.bits - 1)
        var = var + q * q / 12.0
    return np.sqrt(var)
