"""Re-rendering recorded captures: the held-out lamps' observations and how each method's maps are rendered
(app.methods.pipeline.predict)."""

from __future__ import annotations

from collections.abc import Sequence

from app.methods.pipeline import FORWARD_MODELS
from app.methods.prepared import Prepared, prepare
from app.session.store import Session


def forward_name(method: str) -> str:
    """How `predict` re-renders this method's parameters, for the report."""
    return f"{method}'s own forward model" if method in FORWARD_MODELS else "direct light only (eq. 1, with shadows)"


def prepared_for(session: Session, lamps: Sequence[int]) -> Prepared:
    """The observation geometry and recorded values of the given captured lamps (held-out ones included)."""
    return prepare(session, prune=False, lamps=[int(p) for p in lamps])
