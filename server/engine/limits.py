"""Plausible ranges of what a site is told: the workspace, speeds and forces (safety).

A packet in the valid format can still carry nonsense: a corrupted or hostile peer's copy
a billion metres away would, through the copy coupler ko (eq A.8), fling every copy after
it. So every peer packet is checked against limits derived from the session before
anything uses it (the bridge counts a refusal as ``peer:range``, the engine refuses it
too), and device samples against the workspace and the plausible speed. The values and
why they are what they are: ``defaults.py``; reasoning in ``docs/reliability.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

from . import defaults as D
from .packet import PeerPacket
from .session import Session
from .vec import Vec3

__all__ = ["Limits", "limits_for", "packet_violation", "in_box", "clamp_into"]


@dataclass(frozen=True)
class Limits:
    """The workspace (an axis-aligned box, m), the largest plausible speed (m/s) and
    interaction force (N) of one session."""

    workspace_min_m: Vec3
    workspace_max_m: Vec3
    max_speed_m_per_s: float = D.PLAUSIBLE_SPEED_M_PER_S
    max_force_n: float = D.PLAUSIBLE_FORCE_N


def limits_for(session: Session) -> Limits:
    """The session's limits: its box's start ± the workspace half extent on each axis."""
    x0 = session.box.initial_position_m
    h = D.WORKSPACE_HALF_EXTENT_M
    return Limits((x0[0] - h, x0[1] - h, x0[2] - h), (x0[0] + h, x0[1] + h, x0[2] + h))


def in_box(p: Sequence[float], lo: Sequence[float], hi: Sequence[float]) -> bool:
    """``lo <= p <= hi`` on every axis (False for NaN)."""
    return (lo[0] <= p[0] <= hi[0]) and (lo[1] <= p[1] <= hi[1]) and (lo[2] <= p[2] <= hi[2])


def clamp_into(p: Sequence[float], lo: Sequence[float], hi: Sequence[float]) -> list[float]:
    """The point of the box nearest ``p`` (the box's centre for a non-finite axis)."""
    out = []
    for a in range(3):
        c = p[a]
        out.append(0.5 * (lo[a] + hi[a]) if not math.isfinite(c) else min(hi[a], max(lo[a], c)))
    return out


def _norm(v: Sequence[float]) -> float:
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


def packet_violation(p: PeerPacket, limits: Limits) -> str | None:
    """Why ``p`` is implausible, or None. The copy must be inside the workspace; the HIP
    within the workspace grown by its own size on each side (a hand may reach past the
    VE); speeds and forces within the plausible maxima."""
    lo, hi = limits.workspace_min_m, limits.workspace_max_m
    if not in_box(p.copy_pos, lo, hi):
        return f"copy position {p.copy_pos} m is outside the workspace {lo}..{hi}"
    span = [hi[a] - lo[a] for a in range(3)]
    wide_lo = [lo[a] - span[a] for a in range(3)]
    wide_hi = [hi[a] + span[a] for a in range(3)]
    if not in_box(p.hip_pos, wide_lo, wide_hi):
        return f"HIP position {p.hip_pos} m is beyond reach of the workspace"
    vmax = limits.max_speed_m_per_s
    for name, v in (("copy velocity", p.copy_vel), ("HIP velocity", p.hip_vel)):
        if _norm(v) > vmax:
            return f"{name} {_norm(v):.3g} m/s exceeds {vmax:g} m/s"
    fmax = limits.max_force_n
    for name, f in (("interaction force", p.interaction_force), ("user force", p.user_force)):
        if _norm(f) > fmax:
            return f"{name} {_norm(f):.3g} N exceeds {fmax:g} N"
    return None
