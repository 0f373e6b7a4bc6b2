"""Plausible ranges of what a site is told: the workspace, speeds and forces (safety).

A packet in the valid format can still carry nonsense: a corrupted or hostile peer's copy
a billion metres away would, through the copy coupler ko (eq A.8), fling every copy after
it. So every peer packet is checked against limits derived from the session before
anything uses it (the bridge counts a refusal as ``peer:range``, the engine refuses it
too), and device samples against the workspace and the plausible speed. The values and
why they are what they are: ``defaults.py``; reasoning in ``docs/reliability.md``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Sequence

from . import defaults as D
from .packet import PeerPacket
from .session import Session
from .vec import Vec3

__all__ = ["Limits", "limits_for", "packet_violation", "in_box", "clamp_into", "clamp_packet",
           "scaled_limits"]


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


def scaled_limits(limits: Limits, factor: float) -> Limits:
    """``limits`` grown ``factor`` times: the workspace about its centre, the speed and the
    force. What lies beyond ``scaled_limits(limits, 10)`` no honest site sends, however
    far its copy has diverged; between the two a packet is refused but not hostile."""
    lo, hi = limits.workspace_min_m, limits.workspace_max_m
    c = [0.5 * (lo[a] + hi[a]) for a in range(3)]
    h = [0.5 * (hi[a] - lo[a]) * factor for a in range(3)]
    return Limits((c[0] - h[0], c[1] - h[1], c[2] - h[2]), (c[0] + h[0], c[1] + h[1], c[2] + h[2]),
                  limits.max_speed_m_per_s * factor, limits.max_force_n * factor)


def _capped(v: Sequence[float], vmax: float) -> tuple[float, float, float]:
    """``v`` scaled down to a norm just under ``vmax`` (zero if not finite)."""
    if not all(math.isfinite(x) for x in v):
        return (0.0, 0.0, 0.0)
    n = _norm(v)
    if n <= vmax:
        return (v[0], v[1], v[2])
    s = vmax / n * (1.0 - 1e-9)
    return (v[0] * s, v[1] * s, v[2] * s)


def clamp_packet(p: PeerPacket, limits: Limits) -> PeerPacket:
    """``p`` itself when :func:`packet_violation` finds nothing; else the nearest packet
    that passes (positions into their boxes, speeds and forces scaled to their maxima),
    so that a sender whose copy diverged still sends what its peers take, and the
    receivers' guard and recovery, not a refusal, deal with the divergence."""
    if packet_violation(p, limits) is None:
        return p
    lo, hi = limits.workspace_min_m, limits.workspace_max_m
    span = [hi[a] - lo[a] for a in range(3)]
    wide_lo = [lo[a] - span[a] for a in range(3)]
    wide_hi = [hi[a] + span[a] for a in range(3)]
    vmax, fmax = limits.max_speed_m_per_s, limits.max_force_n
    cp, hp = clamp_into(p.copy_pos, lo, hi), clamp_into(p.hip_pos, wide_lo, wide_hi)
    return dataclasses.replace(
        p, copy_pos=(cp[0], cp[1], cp[2]), hip_pos=(hp[0], hp[1], hp[2]),
        copy_vel=_capped(p.copy_vel, vmax), hip_vel=_capped(p.hip_vel, vmax),
        interaction_force=_capped(p.interaction_force, fmax),
        user_force=_capped(p.user_force, fmax))
