"""What the simulated digitizer has on its turntable: render hooks for a built-in scene on the session's rig.

The hooks render with sim/render.py and expose with sim/sensor.py exactly as `refscan simulate` does
(app/acquisition/simulate.py: simulated_capture, capture_seeds), so a capture lit by lamp p alone is deterministic in
(seed, p): the same bytes whether the session ran straight through, was resumed, or was simulated directly.
"""

from __future__ import annotations

from collections.abc import Set

import numpy as np

from app.acquisition.simulate import SimOptions, simulated_capture, simulated_range
from estimation.core.rig import RigConfig
from sim.render import Renderer
from sim.scenes import SCENE_NAMES, get_scene


def scene_names() -> tuple[str, ...]:
    """The built-in scenes a simulated turntable can hold."""
    return SCENE_NAMES


def texture_key(lamps: Set[int], n_lamps: int) -> int:
    """Noise-stream key of a capture: the lamp for a single lamp (as refscan simulate), else past every lamp."""
    if len(lamps) == 1:
        return next(iter(lamps))
    return n_lamps + sum(1 << p for p in lamps)


class SimTurntable:
    """A built-in scene on the turntable, rendered on one rig with one set of render and noise options."""

    def __init__(self, scene: str, rig: RigConfig, options: SimOptions) -> None:
        if scene not in SCENE_NAMES:
            raise ValueError(f"unknown scene {scene!r}; choose one of: {', '.join(SCENE_NAMES)}")
        self.scene, self.rig, self.options = scene, rig, options
        self.renderer = Renderer(get_scene(scene), rig)

    def range_image(self) -> np.ndarray:
        """The range scan [n_rows, n_cols] float32 (NaN where the ray misses), with the options' range noise."""
        return simulated_range(self.renderer, self.options)

    def texture(self, lamps: Set[int]) -> np.ndarray:
        """The exposed texture scan [n_rows, n_cols, 3] with exactly `lamps` lit."""
        return simulated_capture(self.renderer, sorted(lamps), self.options, texture_key(lamps, self.rig.n_lamps))

    def truth(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ground-truth rho_d, rho_s, sigma of the scene at each pixel."""
        return self.renderer.truth()
