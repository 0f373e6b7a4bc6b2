"""Force safety shared by every device adapter: clamp to the limit, fade out on stale data.

Users of haptic SDKs complain most about runaway forces and silent failures. Two rules,
applied to what is written to the hardware, never skipped:

* the force vector's norm never exceeds the device limit (direction kept, so a clamped
  wall still pushes straight out), and a non-finite command renders as zero;
* when positions stop arriving (cable, firmware hang, stalled loop), the force the site
  computes is based on a hand that is no longer where it was: after ``stale_after_s`` it
  is ramped linearly to zero over ``ramp_s`` rather than cut (a cut is itself a jolt).
"""

from __future__ import annotations

import math
from typing import Sequence

from ..engine.vec import Vec3

__all__ = ["clamp_force", "stale_force_scale", "safe_force", "STALE_AFTER_S", "RAMP_S"]

# The one home of the stale-force rule's numbers (loop, adapters, device files, hand client).
STALE_AFTER_S = 0.020       # data older than this: the force starts to ramp down ...
RAMP_S = 0.020              # ... reaching zero this much later (at 40 ms)


def clamp_force(force_n: Sequence[float], max_force_n: float) -> Vec3:
    """``force_n`` with its norm limited to ``max_force_n``; zero if any part is non-finite."""
    fx, fy, fz = float(force_n[0]), float(force_n[1]), float(force_n[2])
    norm = math.sqrt(fx * fx + fy * fy + fz * fz)
    if not math.isfinite(norm):
        return (0.0, 0.0, 0.0)
    if norm <= max_force_n:
        return (fx, fy, fz)
    k = max_force_n / norm
    return (fx * k, fy * k, fz * k)


def stale_force_scale(age_s: float, *, stale_after_s: float = STALE_AFTER_S,
                      ramp_s: float = RAMP_S) -> float:
    """1 while data is fresh, then linearly down to 0 over ``ramp_s`` after ``stale_after_s``."""
    if math.isnan(age_s):                  # unknown age: treat as stale, never as fresh
        return 0.0
    if age_s <= stale_after_s:
        return 1.0
    if ramp_s <= 0.0:
        return 0.0
    return max(0.0, 1.0 - (age_s - stale_after_s) / ramp_s)


def safe_force(force_n: Sequence[float], max_force_n: float, age_s: float, *,
               stale_after_s: float = STALE_AFTER_S, ramp_s: float = RAMP_S) -> Vec3:
    """Clamp, then fade by data age: the force that may be written to a device."""
    fx, fy, fz = clamp_force(force_n, max_force_n)
    k = stale_force_scale(age_s, stale_after_s=stale_after_s, ramp_s=ramp_s)
    return (fx * k, fy * k, fz * k)
