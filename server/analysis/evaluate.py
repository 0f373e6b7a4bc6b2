"""One full evaluation of a session: f1–f3 and the spectral radii, free and contact.

Why: this is the unit of work of the gain optimiser (Ch 6) and the ``cohaptic analyze
--json`` output, so it builds each configuration's model once and reuses it for both the
frequency responses (forcing user only, no user) and the radii (plus all users).
"""

from __future__ import annotations

from typing import Any

from ..engine.session import Session
from ._blas import one_blas_thread
from .measures import DEFAULT_BAND, Band, responses, transparency
from .model import ENVIRONMENTS
from .stability import configuration_models, spectral_radius

__all__ = ["evaluate"]


@one_blas_thread
def evaluate(session: Session, *, forcing_site: int | None = None,
             band: Band = DEFAULT_BAND) -> dict[str, Any]:
    """``{"free": {"f1", "f2", "f3", "spectral_radius": {"all_users", "forcing_user",
    "no_user"}}, "contact": {…}}`` for ``session`` (eq 4.6–4.8, 8.1–8.3; Ch 6 B)."""
    out: dict[str, Any] = {}
    for env in ENVIRONMENTS:
        models = configuration_models(session, env, forcing_site)
        r = responses(session, env, forcing_site=forcing_site, band=band,
                      models=(models["forcing_user"], models["no_user"]))
        out[env] = {**transparency(r, band),
                    "spectral_radius": {c: spectral_radius(m) for c, m in models.items()}}
    return out
