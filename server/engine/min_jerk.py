"""The minimum-jerk blend: the one smooth 0 → 1 path of the code base.

``s(τ) = 10τ³ − 15τ⁴ + 6τ⁵`` has zero velocity and acceleration at both ends, so a hand
or a box moved along it starts and stops without a jolt (Flash & Hogan 1985). Used by the
scenarios' keyframes, the simulated user's transitions, the hand client's reaches, the
box re-synchronisation, and (vectorised) the fast simulator's command tables.
"""

from __future__ import annotations

import numpy as np

__all__ = ["min_jerk", "min_jerk_array"]


def min_jerk(tau: float) -> tuple[float, float]:
    """Minimum-jerk blend s(τ) and ds/dτ for τ in [0, 1] (clamped outside)."""
    if tau <= 0.0:
        return 0.0, 0.0
    if tau >= 1.0:
        return 1.0, 0.0
    t2 = tau * tau
    return t2 * tau * (10.0 - 15.0 * tau + 6.0 * t2), 30.0 * t2 * (1.0 - 2.0 * tau + t2)


def min_jerk_array(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`min_jerk` element-wise over an array of τ (the same values, to rounding)."""
    tau_c = np.clip(tau, 0.0, 1.0)
    t2 = tau_c * tau_c
    s = np.where(tau <= 0.0, 0.0, np.where(tau >= 1.0, 1.0, t2 * tau_c * (10.0 - 15.0 * tau_c + 6.0 * t2)))
    ds = np.where((tau <= 0.0) | (tau >= 1.0), 0.0, 30.0 * t2 * (1.0 - 2.0 * tau_c + t2))
    return s, ds
