"""Predicting captures from recorded parameter maps: the method's own forward model, else direct light (eq. 1)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from app.methods.pipeline import FORWARD_MODELS, EstimationConfig
from app.methods.prepared import Prepared, at_points, prepare
from app.session.store import Session
from estimation.core.rerender import render_direct


def forward_name(method: str) -> str:
    """How `predict` re-renders this method's parameters, for the report."""
    return f"{method}'s own forward model" if method in FORWARD_MODELS else "direct light only (eq. 1, with shadows)"


def predict(prep: Prepared, method: str, maps: dict[str, np.ndarray], cfg: EstimationConfig) -> np.ndarray:
    """Radiance [P, N, 3] of prep's lamps at prep's points, re-rendered from the maps."""
    fn = FORWARD_MODELS.get(method)
    if fn is not None:
        return np.asarray(fn(prep, maps, cfg), np.float64)
    return render_direct(prep.obs, *at_points(prep, maps))


def prepared_for(session: Session, lamps: Sequence[int]) -> Prepared:
    """The observation geometry and recorded values of the given captured lamps (held-out ones included)."""
    return prepare(session, prune=False, lamps=[int(p) for p in lamps])


def usable_values(prep: Prepared) -> tuple[np.ndarray, np.ndarray]:
    """Captured radiance [P, N, 3] (non-finite set to 0) and the usable mask [P, N]: finite and unclipped."""
    sensor = prep.session.rig.sensor
    finite = np.isfinite(prep.images).all(-1)
    usable = finite & (np.where(finite[..., None], prep.images, 0.0) < sensor.saturation * (1 - 1e-6)).all(-1)
    return np.where(np.isfinite(prep.images), prep.images, 0.0) / sensor.gain, usable
