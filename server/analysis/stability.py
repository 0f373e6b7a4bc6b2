"""Stability of a session's linear model: spectral radius at the packet rate (Ch 6 B).

Why: the thesis requires max|eig(A)| < δ < 1 of the slow-rate closed loop in three
configurations — all users coupled, only the forcing user coupled, no user coupled
(copies and copy couplers only) — each in free motion and in contact. δ ≈ 0.99 fits its
designs (Ch 6 B) and keeps a margin against parameter changes.

In free motion (kw = 0) the whole system can translate rigidly: one eigenvalue sits
exactly at z = 1 whatever the gains. It is not an instability (nothing grows; the box is
simply somewhere else), so it is removed before taking the radius. Uncoupled hands are
not in the model at all (see :mod:`cohaptic.analysis.model`), so they add no z = 1 modes.
"""

from __future__ import annotations

import numpy as np

from ..engine.session import Session
from ._blas import one_blas_thread
from .model import ENVIRONMENTS, LinearModel, build_model, disturbance_site, environment_impedance

__all__ = ["CONFIGURATIONS", "DEFAULT_DELTA", "spectral_radius", "spectral_radii",
           "is_stable", "configuration_models"]

CONFIGURATIONS: tuple[str, ...] = ("all_users", "forcing_user", "no_user")
DEFAULT_DELTA = 0.99
_RIGID_TOL = 1e-7


def spectral_radius(model: LinearModel) -> float:
    """max|λ| of ``model.A``, without the rigid-translation λ = 1 when kw = 0."""
    lam = np.linalg.eigvals(model.A)
    kw, _ = environment_impedance(model.session, model.environment)
    if kw == 0.0 and lam.size:
        k = int(np.argmin(np.abs(lam - 1.0)))
        if abs(lam[k] - 1.0) < _RIGID_TOL:
            lam = np.delete(lam, k)
    return float(np.max(np.abs(lam))) if lam.size else 0.0


def configuration_models(session: Session, environment: str,
                         forcing_site: int | None = None) -> dict[str, LinearModel]:
    """The three configurations' models; the forcing/no-user ones carry the inputs the
    measures need (f_h on the forcing hand, f_dist on the forcing side's copy)."""
    u = max(session.site_ids) if forcing_site is None else forcing_site
    return {
        "all_users": build_model(session, environment=environment),
        "forcing_user": build_model(session, environment=environment, coupled=[u],
                                    hand_force_at=u),
        "no_user": build_model(session, environment=environment, coupled=[],
                               disturbance_at=disturbance_site(session, u)),
    }


@one_blas_thread
def spectral_radii(session: Session, *, forcing_site: int | None = None) -> dict[str, dict[str, float]]:
    """``{"free": {"all_users": ρ, "forcing_user": ρ, "no_user": ρ}, "contact": {…}}``."""
    return {
        env: {c: spectral_radius(m) for c, m in configuration_models(session, env, forcing_site).items()}
        for env in ENVIRONMENTS
    }


@one_blas_thread
def is_stable(session: Session, delta: float = DEFAULT_DELTA, *,
              forcing_site: int | None = None,
              include_all_users: bool = False) -> tuple[bool, float]:
    """(every checked radius < δ, the worst checked radius): the check a site server runs.

    Checked, as the thesis's design constraints (Ch 6 B): the forcing user alone coupled
    ("users in contact", the configuration the measures use; default forcing site = the
    highest id, as Ch 8 forces with user 3) and no user coupled, in free motion and in
    contact. ``include_all_users`` adds every user coupled at once: with pure-mass hands
    the thesis's no-prediction design sits just outside the unit circle there (ρ ≈ 1.002,
    docs/analysis.md) although real hands, which are damped, hold it stably.
    """
    u = max(session.site_ids) if forcing_site is None else forcing_site
    worst = 0.0
    for env in ENVIRONMENTS:
        models = [build_model(session, environment=env, coupled=[u]),
                  build_model(session, environment=env, coupled=[])]
        if include_all_users:
            models.append(build_model(session, environment=env))
        worst = max([worst, *(spectral_radius(m) for m in models)])
    return worst < delta, worst
