"""What a site knows of one remote site: the newest packet, held, extrapolated, faded.

The receiver keeps the newest packet by sequence number and holds it between arrivals
(the multi-rate model's zero-order hold, §3.3); an overdue packet is extrapolated along its
velocities for at most MAX_EXTRAPOLATION_S (lost-packet recovery, thesis 9.2). A silent
link fades its couplers out smoothly and back in when packets return, so the copies
re-converge without a jolt. A sync guard trips a link whose copies diverge (delays far
beyond the design): fast fade out, hold, fade back in. All times are the receiving site's
clock; numbers and reasoning: ``docs/engine.md`` (receiver, sync guard).
"""

from __future__ import annotations

from . import defaults as D
from .deadband import reconstruct
from .packet import PeerPacket

__all__ = ["PeerLink", "smoothstep"]

_STALE_RESET_PACKETS = 8     # a silence's worth of older-numbered packets, at least this many


def smoothstep(u: float) -> float:
    """C¹ ramp from 0 to 1 on [0, 1]: fades start and end with zero slope."""
    if u <= 0.0:
        return 0.0
    if u >= 1.0:
        return 1.0
    return u * u * (3.0 - 2.0 * u)


class PeerLink:
    """Receive-side state of one link (at site i, about remote site j)."""

    __slots__ = (
        "remote_id", "packet_period_s", "max_extrapolation_s", "silent_after_s", "fade_s",
        "packet", "arrival_s", "ramp", "weight",
        "hip_pos", "hip_vel", "copy_pos", "copy_vel", "interaction_force", "user_force",
        "received", "accepted", "stale", "duplicates", "lost", "extrapolating",
        "guard_m", "guard_hold_s", "guard_fade_s", "engage_limit_m", "guard_trips", "_hold_until_s", "_engaged_ref_m",
        "reconstruction",
        "order_resets", "_stale_run", "_reorder",
    )

    def __init__(self, remote_id: int, packet_period_s: float, *,
                 max_extrapolation_s: float = D.MAX_EXTRAPOLATION_S,
                 silent_after_s: float = D.LINK_SILENT_AFTER_S,
                 fade_s: float = D.LINK_FADE_S,
                 guard_m: float = D.SYNC_GUARD_M,
                 guard_hold_s: float = D.SYNC_GUARD_HOLD_S,
                 engage_limit_m: float = D.RUNAWAY_RADIUS_M,
                 guard_fade_s: float = D.SYNC_GUARD_FADE_S) -> None:
        self.remote_id = remote_id
        self.packet_period_s = packet_period_s
        self.max_extrapolation_s = max_extrapolation_s
        self.silent_after_s = silent_after_s
        self.fade_s = fade_s
        self.packet: PeerPacket | None = None
        self.arrival_s = 0.0
        self.ramp = 0.0            # linear fade state in [0, 1]
        self.weight = 0.0          # smoothstep(ramp): what multiplies the couplers
        self.hip_pos = [0.0, 0.0, 0.0]
        self.hip_vel = [0.0, 0.0, 0.0]
        self.copy_pos = [0.0, 0.0, 0.0]
        self.copy_vel = [0.0, 0.0, 0.0]
        self.interaction_force = [0.0, 0.0, 0.0]
        self.user_force = [0.0, 0.0, 0.0]
        self.received = self.accepted = self.stale = self.duplicates = self.lost = 0
        self.extrapolating = False
        self.guard_m = guard_m
        self.guard_hold_s = guard_hold_s
        self.engage_limit_m = engage_limit_m
        self.guard_fade_s = guard_fade_s
        self.guard_trips = 0
        self._hold_until_s = -1.0
        self._engaged_ref_m: float | None = None
        # ordering (safety): a held packet that nothing newer follows for a silence while
        # older-numbered ones keep coming is not the peer's stream any more (it
        # restarted, or the number was forged): forget it (see :meth:`accept`)
        self.order_resets = 0
        self._stale_run = 0
        self._reorder = False
        # A sender's deadband (deadband.py) leaves gaps on purpose: then its data are
        # reconstructed by its rule (hold, or extrapolate from arrival), which it mirrors.
        self.reconstruction = None

    def seed(self, packet: PeerPacket, now_s: float) -> None:
        """Start as if ``packet`` had just arrived and the link were fully faded in (a
        session whose sites start from one agreed initial state)."""
        self.packet, self.arrival_s = packet, now_s
        self.ramp = self.weight = 1.0
        self._hold(packet)

    def accept(self, packet: PeerPacket, now_s: float) -> bool:
        """Offer a packet; keep it only if it is newer than what we hold."""
        self.received += 1
        held = self.packet
        if held is not None and not self._reorder:
            if packet.seq <= held.seq and not self._stream_lost(now_s):
                if packet.seq == held.seq:
                    self.duplicates += 1
                else:
                    self.stale += 1
                return False
            if packet.seq > held.seq:
                self.lost += packet.seq - held.seq - 1
        self._reorder = False
        self._stale_run = 0
        self.accepted += 1
        self.packet, self.arrival_s = packet, now_s
        self._hold(packet)
        return True

    def _stream_lost(self, now_s: float) -> bool:
        """One more packet not newer than the held one: True (and counted as a reset)
        when only such packets have come for longer than a silence, at least
        ``_STALE_RESET_PACKETS`` of them: the sender's numbering has started again."""
        self._stale_run += 1
        if self._stale_run >= _STALE_RESET_PACKETS and now_s - self.arrival_s > self.silent_after_s:
            self.order_resets += 1
            return True
        return False

    def reset_order(self) -> None:
        """The peer is a new instance: accept its next packet whatever its number (the
        held state stays, so nothing jumps; the fade rules apply as always)."""
        self._reorder = True
        self.order_resets += 1

    def _hold(self, p: PeerPacket) -> None:
        for a in range(3):
            self.hip_pos[a] = p.hip_pos[a]
            self.hip_vel[a] = p.hip_vel[a]
            self.copy_pos[a] = p.copy_pos[a]
            self.copy_vel[a] = p.copy_vel[a]
            self.interaction_force[a] = p.interaction_force[a]
            self.user_force[a] = p.user_force[a]

    def age_s(self, now_s: float) -> float:
        """Time since the held packet arrived (s); infinite before the first."""
        return now_s - self.arrival_s if self.packet is not None else float("inf")

    def refresh(self, now_s: float, dt_s: float) -> None:
        """Once per control period: extrapolate if overdue, advance the fade."""
        p = self.packet
        if p is None:
            self.ramp = self.weight = 0.0
            return
        age = now_s - self.arrival_s
        overdue = age - self.packet_period_s
        self.extrapolating = overdue > 0.5 * self.packet_period_s
        db = self.reconstruction
        if db is not None:
            self.extrapolating = db.receiver == "extrapolate" and age > 0.0
            if self.extrapolating:
                self.hip_pos[:] = reconstruct(p.hip_pos, p.hip_vel, age, db)
                self.copy_pos[:] = reconstruct(p.copy_pos, p.copy_vel, age, db)
        elif self.extrapolating:
            extra = min(overdue, self.max_extrapolation_s)
            for a in range(3):
                self.hip_pos[a] = p.hip_pos[a] + p.hip_vel[a] * extra
                self.copy_pos[a] = p.copy_pos[a] + p.copy_vel[a] * extra
        step = dt_s / self.fade_s if self.fade_s > 0 else 1.0
        ramp = self.ramp
        held = now_s < self._hold_until_s
        if held or age > self.silent_after_s:
            if ramp > 0.0:
                down = dt_s / self.guard_fade_s if held and self.guard_fade_s > 0 else step
                self.ramp = max(0.0, ramp - down)
                self.weight = smoothstep(self.ramp)
        elif ramp < 1.0:
            self.ramp = min(1.0, ramp + step)
            self.weight = smoothstep(self.ramp)

    def check_guard(self, discrepancy_m: float, now_s: float) -> bool:
        """Trip the guard if synchronisation has visibly failed; True when it trips.

        Armed whenever the link has any weight, including while it fades in: the
        reference is the discrepancy when it started to engage, and a link never engages
        on a copy farther than ``engage_limit_m`` (it stays out and retries later).
        """
        if self.weight == 0.0:
            self._engaged_ref_m = None
            return False
        if self._engaged_ref_m is None:
            if discrepancy_m > self.engage_limit_m:
                self.trip(now_s)
                return True
            self._engaged_ref_m = discrepancy_m
        if discrepancy_m > max(self.guard_m, 2.0 * self._engaged_ref_m):
            self.trip(now_s)
            return True
        return False

    def trip(self, now_s: float) -> None:
        """Fade this link out now and keep it out for ``guard_hold_s``."""
        if now_s < self._hold_until_s:
            return
        self._hold_until_s = now_s + self.guard_hold_s
        self.guard_trips += 1
        self._engaged_ref_m = None

    def stats(self) -> dict[str, float | int | bool]:
        """The receiver's counters and state, for the API and the metrics."""
        return {
            "received": self.received, "accepted": self.accepted, "stale": self.stale,
            "duplicates": self.duplicates, "lost": self.lost, "weight": self.weight,
            "extrapolating": self.extrapolating, "guard_trips": self.guard_trips,
            "order_resets": self.order_resets,
        }
