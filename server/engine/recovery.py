"""Re-synchronising a copy that left the workspace or split from the mesh (safety).

The sync guard (:mod:`.peer`) cuts couplers that diverge, but it cannot bring a copy
back: a box flung out of the workspace (by a hostile packet, a device fault) or copies
drifted farther apart than the engage limit never re-engage, and the VE stays split for
good. A site in that state moves its box kinematically along a minimum-jerk path
(:mod:`.min_jerk`: zero velocity and acceleration at both ends) to the robust
consensus of the mesh: the component-wise median of its live peers' copies (one bad copy
of three cannot move it), or its start when no peer is usable; at most
``RECOVERY_SPEED_M_PER_S``. Then the ordinary dynamics (eq A.5) and the links' fade-in
(thesis 9.2) take over. Nominal runs never trigger it. Reasoning: ``docs/reliability.md``.
"""

from __future__ import annotations

from typing import Sequence

from . import defaults as D
from .min_jerk import min_jerk

__all__ = ["median", "consensus", "blend_duration_s", "Resync"]


def median(values: Sequence[float]) -> float:
    """The median of a non-empty sequence (the mean of the middle two for an even count)."""
    s = sorted(values)
    n = len(s)
    return s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])


def consensus(points: Sequence[Sequence[float]]) -> list[float]:
    """Component-wise median of 3-vectors (robust to one outlier among three)."""
    return [median([p[a] for p in points]) for a in range(3)]


_PEAK_SLOPE = min_jerk(0.5)[1]      # 15/8: the blend's steepest point


def blend_duration_s(distance_m: float, *, max_speed_m_per_s: float = D.RECOVERY_SPEED_M_PER_S,
                     min_s: float = D.RECOVERY_MIN_S) -> float:
    """How long to take over ``distance_m``: the minimum-jerk path's peak slope is 15/8
    (at mid-way), so a path of length d over T peaks at 15·d/(8·T); T keeps that at
    ``max_speed_m_per_s``."""
    return max(min_s, _PEAK_SLOPE * distance_m / max_speed_m_per_s)


class Resync:
    """One re-synchronisation in progress: from where, since when, for how long."""

    __slots__ = ("active", "start_pos", "t0_s", "duration_s", "anchor", "count")

    def __init__(self) -> None:
        self.active = False
        self.start_pos = [0.0, 0.0, 0.0]
        self.t0_s = 0.0
        self.duration_s = D.RECOVERY_MIN_S
        self.anchor: list[float] | None = None    # our own copy's vote (split case), or None
        self.count = 0

    def begin(self, start_pos: Sequence[float], target: Sequence[float], now_s: float,
              anchor: Sequence[float] | None) -> None:
        """Start a path at ``start_pos`` (inside the workspace) toward ``target``."""
        self.active = True
        self.start_pos[:] = start_pos[:3]
        self.t0_s = now_s
        d = sum((target[a] - start_pos[a]) ** 2 for a in range(3)) ** 0.5
        self.duration_s = blend_duration_s(d)
        self.anchor = list(anchor) if anchor is not None else None
        self.count += 1

    def pose(self, now_s: float, target: Sequence[float], target_vel: Sequence[float],
             out_pos: list[float], out_vel: list[float]) -> bool:
        """The box's state on the path at ``now_s`` (written into ``out_pos``/``out_vel``);
        True once the path has ended (the state is then the target's)."""
        u = (now_s - self.t0_s) / self.duration_s
        if u >= 1.0:
            out_pos[:] = target[:3]
            out_vel[:] = target_vel[:3]
            self.active = False
            return True
        u = max(0.0, u)
        s, ds_du = min_jerk(u)
        ds = ds_du / self.duration_s
        x0 = self.start_pos
        for a in range(3):
            out_pos[a] = x0[a] + s * (target[a] - x0[a])
            out_vel[a] = ds * (target[a] - x0[a]) + s * target_vel[a]
        return False
