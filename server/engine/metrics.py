"""Run metrics: copy discrepancy, user force, and a stability verdict.

* discrepancy(t) = the largest distance between any two copies of the box, the
  quantity the thesis's f2/f3 measure in the frequency domain (Ch 4.1);
* RMS user force over sites and time (the effort of Fig 7.4);
* stable = every value finite, nothing left the workspace, and the energy of the copies'
  *relative* motion (Σ ½ m |v_i − v̄|², which synchronisation must keep small) does not
  grow: its mean over the last quarter of the run is below ``growth_limit`` times its
  mean over the second quarter. An unstable coupling grows exponentially and fails this
  by orders of magnitude; a stable one under a periodic task stays within a small factor.
  A run in which the sync guard had to cut the couplers (``peer.py``) is not stable either:
  the guard kept it bounded, the coupling failed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

__all__ = ["RunMetrics", "discrepancy_series", "relative_kinetic_energy", "compute_metrics"]

WORKSPACE_LIMIT_M = 1.0


@dataclass(frozen=True)
class RunMetrics:
    rms_discrepancy_m: float
    peak_discrepancy_m: float
    final_discrepancy_m: float
    rms_user_force_n: float
    stable: bool
    reason: str


def discrepancy_series(boxes: Sequence[np.ndarray]) -> np.ndarray:
    """max over pairs i<j of |x_oi − x_oj| per row; ``boxes`` are (rows, 3) arrays."""
    rows = boxes[0].shape[0]
    out = np.zeros(rows)
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            out = np.maximum(out, np.linalg.norm(boxes[i] - boxes[j], axis=1))
    return out


def relative_kinetic_energy(boxes: Sequence[np.ndarray], mass_kg: float, dt_s: float) -> np.ndarray:
    """Σ_i ½ m |v_i − v̄|² per row, velocities by finite differences of positions."""
    vel = [np.gradient(b, dt_s, axis=0) for b in boxes]
    mean = sum(vel) / len(vel)
    return sum(0.5 * mass_kg * np.sum((v - mean) ** 2, axis=1) for v in vel)


def compute_metrics(boxes: Sequence[np.ndarray], forces: Sequence[np.ndarray], *,
                    mass_kg: float, dt_s: float, aborted: str = "",
                    growth_limit: float = 10.0, guard_trips: int = 0) -> RunMetrics:
    """The run's figures from every site's box positions and user forces."""
    rows = boxes[0].shape[0]
    finite = all(np.isfinite(b).all() for b in boxes) and all(np.isfinite(f).all() for f in forces)
    if rows < 8 or not finite:
        return RunMetrics(0.0, 0.0, 0.0, 0.0, False, aborted or "non-finite state")
    d = discrepancy_series(boxes)
    rms_d = float(np.sqrt(np.mean(d ** 2)))
    f = np.concatenate([np.linalg.norm(x, axis=1) for x in forces])
    rms_f = float(np.sqrt(np.mean(f ** 2)))
    reason = aborted
    if not reason and guard_trips:
        reason = f"the sync guard cut the couplers {guard_trips} times"
    if not reason and max(float(np.abs(b).max()) for b in boxes) > WORKSPACE_LIMIT_M:
        reason = f"a copy left the {WORKSPACE_LIMIT_M:g} m workspace"
    if not reason and len(boxes) > 1:
        e = relative_kinetic_energy(boxes, mass_kg, dt_s)
        q = rows // 4
        middle, tail = float(np.mean(e[q:2 * q])), float(np.mean(e[3 * q:]))
        floor = 1e-12 * max(1.0, float(np.max(e)))   # numerically still: not growing
        if tail > growth_limit * middle + floor and tail > 1e-9:
            reason = f"relative energy grew {tail / max(middle, 1e-300):.3g}x"
    return RunMetrics(rms_d, float(d.max()), float(d[-1]), rms_f, not reason, reason or "ok")
