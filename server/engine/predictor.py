"""The n-step state predictor of the box copy (eq 5.1–5.5).

Each site sends, instead of its copy's actual state, the state predicted one link delay
ahead, so that the remote coupler ko_ij pulls toward where the copy *will* be when the
packet arrives (Ch 5.1). The model is the copy's own mass-damper (eq 5.2) with the net
force held constant over the horizon (eq 5.5, the thesis's stated limitation). For a
force held constant the ZOH discretisation is exact, so n steps at Tt equal the
continuous solution at τ = n·Tt; that closed form is evaluated directly, which also serves
horizons that are not whole packet periods (measured delays, thesis 9.2; formulas in
``docs/engine.md``).
"""

from __future__ import annotations

import math

__all__ = ["predict_axis", "predict"]


def _phi(a: float, tau: float) -> tuple[float, float, float]:
    """(e^{−aτ}, (1 − e^{−aτ})/a, (τ − (1 − e^{−aτ})/a)/a), stable as a → 0."""
    at = a * tau
    if at < 1e-6:
        # Series: (1-e)/a = τ(1 - aτ/2 + ...), (τ - (1-e)/a)/a = τ²/2 (1 - aτ/3 + ...)
        return 1.0 - at, tau * (1.0 - 0.5 * at), 0.5 * tau * tau * (1.0 - at / 3.0)
    em1 = -math.expm1(-at)          # 1 - e^{-aτ}
    g = em1 / a
    return 1.0 - em1, g, (tau - g) / a


def predict_axis(x: float, v: float, f: float, *, mass_kg: float, damping_n_s_per_m: float,
                 horizon_s: float) -> tuple[float, float]:
    """Position and velocity ``horizon_s`` ahead under constant force ``f`` (eq 5.5).

    ``f`` is the net force on the copy *without* its own damping term −b·v: the model
    already contains it (eq 5.2).
    """
    if horizon_s <= 0.0:
        return x, v
    a = damping_n_s_per_m / mass_kg
    e, g, h = _phi(a, horizon_s)
    return x + v * g + f / mass_kg * h, v * e + f / mass_kg * g


def predict(pos: list[float], vel: list[float], force: list[float], *, mass_kg: float,
            damping_n_s_per_m: tuple[float, float, float], horizon_s: float,
            out_pos: list[float], out_vel: list[float]) -> None:
    """Per-axis :func:`predict_axis` into ``out_pos``/``out_vel`` (no allocation)."""
    for a in range(3):
        out_pos[a], out_vel[a] = predict_axis(
            pos[a], vel[a], force[a], mass_kg=mass_kg,
            damping_n_s_per_m=damping_n_s_per_m[a], horizon_s=horizon_s)
