"""A squeeze-aware transparency measure: both users coupled (beyond eq 4.7, 6.1).

Why: the thesis's f2 couples only the forcing user, so a design is never scored on what
happens when two people press the box from opposite sides. Then each copy balances its
own user's push against the remote user's coupler and the copy coupler, and the copies
sit apart by Δ = F·(1 − kff)/(kfb·k12 + ko) per newton of squeeze (docs/engine.md); the
published FF + prediction design, with its weak couplers, is worst at it. Here, with
every user coupled, users u and j push their hands with +F and −F (no net force, so no
rigid drift): the response Δ(Ω) = (x_ou − x_oj)/F over the band, its static value at
Ω → 0 included, as a mean |Δ|·k_ref with k_ref = 100 N/m (so 10 mm/N scores 1, the size
of f2 + f3). Averaged over the users j ≠ u. How it changes the optimum: docs/beyond.md.
"""

from __future__ import annotations

import numpy as np

from ..engine.session import Session
from .measures import DEFAULT_BAND, Band, frequency_response
from .model import ENVIRONMENTS, build_model

__all__ = ["K_REF_N_PER_M", "squeeze_response", "squeeze_measure", "squeeze_measures"]

K_REF_N_PER_M = 100.0


def squeeze_response(session: Session, environment: str, u: int, j: int,
                     omegas: np.ndarray) -> np.ndarray:
    """(x_ou − x_oj) per newton of squeeze (+1 N on hand u, −1 N on hand j), all coupled."""
    cols = {}
    for i in (u, j):
        m = build_model(session, environment=environment, coupled=None, hand_force_at=i)
        g = frequency_response(m, omegas)[:, :, m.input_index("f_hand", i)]
        cols[i] = (g[:, m.output_index("x_o", u)], g[:, m.output_index("x_o", j)])
    (xu_u, xj_u), (xu_j, xj_j) = cols[u], cols[j]
    return (xu_u - xu_j) - (xj_u - xj_j)


def squeeze_measure(session: Session, environment: str = "free", *,
                    forcing_site: int | None = None, band: Band = DEFAULT_BAND) -> float:
    """Band mean of |Δ(Ω)|·k_ref over the users j ≠ u squeezing against u."""
    u = max(session.site_ids) if forcing_site is None else forcing_site
    om = np.concatenate([[1e-6], band.omegas()])   # the static squeeze counts too
    vals = [band.mean(om, np.abs(squeeze_response(session, environment, u, j, om)) * K_REF_N_PER_M)
            for j in session.site_ids if j != u]
    return float(np.mean(vals))


def squeeze_measures(session: Session, *, forcing_site: int | None = None,
                     band: Band = DEFAULT_BAND) -> dict[str, float]:
    """``{"free": …, "contact": …}``: the squeeze measure in both environments."""
    return {env: squeeze_measure(session, env, forcing_site=forcing_site, band=band)
            for env in ENVIRONMENTS}
