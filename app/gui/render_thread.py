"""Re-lighting off the GUI thread: a render thread that always renders the latest light the operator asked for."""

from __future__ import annotations

import statistics
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
from PySide6.QtCore import QThread, Signal
from PySide6.QtGui import QImage

from app.gui.imaging import auto_exposure, to_qimage, tone_map
from app.methods.relight import RelightScene, RelitSurface, ViewSpec, render_relit, view_scene


@dataclass(frozen=True)
class FrameRequest:
    """What to render: surface, view, light, shadows or not, exposure scale (None = automatic) and offset."""

    surface: RelitSurface
    spec: ViewSpec
    light: np.ndarray
    shadows: bool
    exposure: float | None
    stops: float


class RenderThread(QThread):
    """Renders requests one at a time; requests made while busy collapse into the newest (follows the mouse)."""

    frame = Signal(QImage, float, object, int)    # image, render ms, the light position, points shown
    failed = Signal(str)

    def __init__(self) -> None:
        super().__init__()
        self._cond = threading.Condition()
        self._pending: FrameRequest | None = None
        self._stop = False
        self.times_ms: deque[float] = deque(maxlen=100)
        self.exposure: float | None = None
        self._scene: RelightScene | None = None
        self._surface: RelitSurface | None = None

    def request(self, req: FrameRequest) -> None:
        """Ask for a frame (replaces any request not started yet)."""
        with self._cond:
            self._pending = req
            self._cond.notify()

    def median_ms(self) -> float | None:
        """Median render time of the recent frames (ms)."""
        return statistics.median(self.times_ms) if self.times_ms else None

    def stop(self) -> None:
        """End the thread (waits for the frame in progress)."""
        with self._cond:
            self._stop = True
            self._cond.notify()
        self.wait(5000)

    def run(self) -> None:
        """Take the newest request, render, tone-map, emit; until stopped."""
        while True:
            with self._cond:
                while self._pending is None and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                req, self._pending = self._pending, None
            try:
                self._render(req)
            except Exception as exc:  # a failed frame is a message, never a crash
                self.failed.emit(f"re-light: {type(exc).__name__}: {exc}")

    def _scene_for(self, req: FrameRequest) -> RelightScene:
        """The view's scene, built when the surface or the view changed (the camera hits are cast then)."""
        if self._scene is None or self._surface is not req.surface or self._scene.view_spec != req.spec:
            self._scene, self._surface = view_scene(req.surface, req.spec), req.surface
        return self._scene

    def _render(self, req: FrameRequest) -> None:
        """One frame; its render + tone-map time is recorded (building a new view's scene is not)."""
        scene = self._scene_for(req)
        t0 = time.perf_counter()
        rad = render_relit(scene, req.light, shadows=req.shadows)
        exposure = req.exposure if req.exposure is not None else auto_exposure(rad)
        self.exposure = exposure
        img = to_qimage(tone_map(rad, exposure * 2.0 ** req.stops))
        ms = (time.perf_counter() - t0) * 1000.0
        self.times_ms.append(ms)
        self.frame.emit(img, ms, req.light, len(scene.pixels))
