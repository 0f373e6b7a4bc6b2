"""One site's copy of the virtual environment, stepped at the control period (Ch 3.3, 7.1.2).

:class:`SiteVE` holds the box copy, the avatars, the wall and one :class:`PeerLink` per
remote site; :meth:`SiteVE.step` advances one period in the order of the thesis's discrete
model (Appendix A): HIP sample and arrived packets in, forces from the state at k (local
coupler, remote users by feedback eq 5.6 and/or feedforward eq 5.7–5.8, copy couplers, wall,
damping; eq A.8), packets out (predicted one link delay ahead under the predictive schemes,
eq 5.5), then the ZOH integration (eq A.5) with the device force rendered over the next
period (eq A.6–A.7). Under ``centralized`` (Ch 3.1.1) only the hub has a box and clients
render the force it sends back. Pure code: no clock, no I/O; ``time_s`` is ``tick × Tc``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any, Mapping, Sequence

from . import defaults as D
from .contact import FaceContact, OnsetImpulse, box_face_force, grasp_force, wall_force
from .integrator import zoh_step
from .deadband import DeadbandSender
from .force_predictor import ForceTrend, predict_coupled, predict_ramp
from .limits import clamp_into, in_box, limits_for, packet_violation
from .packet import PeerPacket, RelayedHand
from .passivity import SitePassivity
from .peer import PeerLink
from .predictor import predict
from .recovery import Resync, consensus
from .session import PairGains, Session
from .vec import Vec3

__all__ = ["SiteVE", "SiteSnapshot", "PeerSnapshot"]


def _t(v: Sequence[float]) -> Vec3:
    return (float(v[0]), float(v[1]), float(v[2]))


@dataclass(frozen=True)
class PeerSnapshot:
    """What a site shows of one peer: its copy and avatar as last received."""

    site_id: int
    copy_pos: Vec3
    copy_vel: Vec3
    hip_pos: Vec3
    weight: float
    age_s: float
    extrapolating: bool
    prediction_horizon_s: float
    coupling_force: Vec3           # force on the local copy from this peer (copy + remote user)


@dataclass(frozen=True)
class SiteSnapshot:
    """A consistent read of one site's VE after a tick (for API, viewer, recordings)."""

    site_id: int
    tick: int
    time_s: float
    scheme: str
    box_pos: Vec3
    box_vel: Vec3
    hip_pos: Vec3
    hip_vel: Vec3
    user_force: Vec3              # rendered to this site's device (after clipping)
    local_force: Vec3             # this user's force on the local copy
    sync_force: Vec3              # all peers' forces on the local copy
    wall_force: Vec3
    contact: bool                 # this user touches the local copy
    wall_contact: bool
    force_clipped: bool
    predicted_pos: Vec3           # the copy state last transmitted (predicted if predictive)
    peers: tuple[PeerSnapshot, ...] = field(default_factory=tuple)

    def to_dict(self) -> dict[str, Any]:
        """The snapshot as nested plain dicts and tuples: ``dataclasses.asdict``'s result,
        built field by field (every value is immutable: asdict's deep copy was a tenth of
        the site's ``GET /api/state``)."""
        doc = {name: getattr(self, name) for name in _SITE_FIELDS}
        doc["peers"] = tuple({name: getattr(p, name) for name in _PEER_FIELDS} for p in self.peers)
        return doc


_SITE_FIELDS = tuple(f.name for f in fields(SiteSnapshot))
_PEER_FIELDS = tuple(f.name for f in fields(PeerSnapshot))


class SiteVE:
    """The local VE of ``site_id``: its box copy, its avatar, and its view of the peers."""

    def __init__(
        self,
        session: Session,
        site_id: int,
        *,
        hip_pos: Sequence[float] = (0.0, 0.0, 0.0),
        grasp_offsets: Mapping[int, Sequence[float]] | None = None,
        seed_peers: Mapping[int, PeerPacket] | None = None,
    ) -> None:
        self.session = session
        self.site_id = site_id
        me = session.site(site_id)
        self.config = me
        self.dt = session.control_period_s
        self.tick = 0
        self.centralized = session.scheme == "centralized"
        self.is_hub = self.centralized and site_id == session.hub_id
        self.has_box = not self.centralized or self.is_hub
        self.push = session.interaction == "push"
        self.kfb = session.feedback_gain
        self.kff = session.feedforward_gain if session.uses_feedforward else 0.0
        self.use_fb = session.scheme != "centralized"
        self.predictive = session.uses_prediction
        self.planar = session.planar
        self.mass = session.box.mass_kg
        self.half = session.box.half_extents_m
        self.box_damping = session.box.damping_n_s_per_m
        self.wall = session.wall
        # state
        self.box_pos = list(session.box.initial_position_m)
        self._start = tuple(session.box.initial_position_m)
        self.box_vel = [0.0, 0.0, 0.0]
        self.hip_pos = [float(c) for c in hip_pos]
        self.hip_vel = [0.0, 0.0, 0.0]
        offsets = grasp_offsets or {}
        self._offset = {sid: _t(offsets.get(sid, (0.0, 0.0, 0.0))) for sid in session.site_ids}
        # peers
        self.peer_ids = session.peers(site_id)
        self.links: dict[int, PeerLink] = {
            j: PeerLink(j, session.packet_period_s(site_id, j)) for j in self.peer_ids
        }
        self.gains: dict[int, PairGains] = {}
        for j in self.peer_ids:
            self.gains[j] = (session.gains(site_id, j) if not self.centralized
                             else PairGains(session.site(j).local_stiffness_n_per_m,
                                            session.site(j).local_damping_n_s_per_m, 0.0, 0.0))
        self.horizon_s: dict[int, float] = {
            j: session.one_way_delay_s(site_id, j) for j in self.peer_ids
        }
        self.period_ticks: dict[int, int] = {
            j: max(1, round(session.packet_period_s(site_id, j) / self.dt)) for j in self.peer_ids
        }
        self._seq: dict[int, int] = {j: 0 for j in self.peer_ids}
        self._remote_contact: dict[int, FaceContact] = {j: FaceContact() for j in self.peer_ids}
        self._local_contact = FaceContact()
        self._hip_wall_touching = False
        self._impulse = OnsetImpulse(me.hand_mass_kg, self.dt, session.contact_impulse_samples)
        # outputs of the last step
        self.local_force = [0.0, 0.0, 0.0]
        self.sync_force = [0.0, 0.0, 0.0]
        self.peer_force: dict[int, list[float]] = {j: [0.0, 0.0, 0.0] for j in self.peer_ids}
        self.wall_force = [0.0, 0.0, 0.0]
        self.net_force = [0.0, 0.0, 0.0]
        self.user_force = [0.0, 0.0, 0.0]
        self.force_clipped = False
        self.guard_trips = 0
        self.contact = False
        self.wall_contact = False
        self.sent_pos = list(self.box_pos)
        self.sent_vel = [0.0, 0.0, 0.0]
        self._f_ex = [0.0, 0.0, 0.0]
        self._damp = (self.box_damping, self.box_damping, self.box_damping)
        self._tmp = [0.0, 0.0, 0.0]
        self._hub_user_force: dict[int, list[float]] = {j: [0.0, 0.0, 0.0] for j in self.peer_ids}
        # safety: plausible ranges and the re-synchronisation of a lost copy (limits.py,
        # recovery.py); neither acts in a nominal run
        self.limits = limits_for(session)
        self.range_rejections = 0
        self.resync = Resync()
        self._away_since_s: float | None = None
        for j, pkt in (seed_peers or {}).items():
            if j in self.links:
                self.links[j].seed(pkt, 0.0)
        self._init_extensions(session)

    def _init_extensions(self, session: Session) -> None:
        """Beyond the thesis (docs/beyond.md): passivity backstop, deadband, force trend.
        All None by default, so the default tick is exactly the thesis's."""
        on = not self.centralized
        self.passivity = (SitePassivity(session.passivity, self.peer_ids, self.dt)
                          if on and session.passivity.enabled else None)
        self._pf = [0.0, 0.0, 0.0]
        self._cf = [0.0, 0.0, 0.0]
        db = session.deadband
        self.deadband: dict[int, DeadbandSender] | None = None
        if on and db.enabled:
            self.deadband = {}
            for j in self.peer_ids:
                g = session.gains(j, self.site_id)     # what the receiver multiplies errors by
                self.deadband[j] = DeadbandSender(
                    db, copy_k=g.copy_stiffness_n_per_m, copy_b=g.copy_damping_n_s_per_m,
                    user_k=g.user_stiffness_n_per_m, user_b=g.user_damping_n_s_per_m,
                    kfb=self.kfb, kff=self.kff)
                self.links[j].reconstruction = db
        self.force_trend = (ForceTrend(min(self.period_ticks.values(), default=8), self.dt)
                            if on and self.predictive and session.force_predictor == "linear"
                            else None)
        # hands predicted over each link's horizon (None: sent as measured), and a
        # star's relay: the hub forwards the leaves' hands, a leaf couples them as users
        self.hand_predictor = session.hand_predictor if session.hand_predictor != "none" else None
        self.relays = on and session.relay_via == self.site_id
        self._relayed_contact: dict[int, FaceContact] = (
            {j: FaceContact() for j in session.site_ids if j not in (self.site_id, session.relay_via)}
            if on and session.relay_via is not None and session.relay_via != self.site_id else {})

    # ------------------------------------------------------------------ inputs
    @property
    def time_s(self) -> float:
        """This site's time: ``tick × Tc`` (s)."""
        return self.tick * self.dt

    def set_hip(self, pos: Sequence[float], vel: Sequence[float]) -> None:
        """The device's HIP sample for this tick (metres, m/s, VE frame)."""
        hp, hv = self.hip_pos, self.hip_vel
        hp[0], hp[1], hp[2] = pos[0], pos[1], pos[2]
        hv[0], hv[1], hv[2] = vel[0], vel[1], vel[2]

    def receive(self, packet: PeerPacket) -> bool:
        """Offer a packet from a peer; False if it is from no peer of ours, not newer, or
        implausible (outside the session's limits: counted in ``range_rejections``)."""
        link = self.links.get(packet.site_id)
        if link is None:
            return False
        if packet_violation(packet, self.limits) is not None:
            self.range_rejections += 1
            return False
        return link.accept(packet, self.time_s)

    def reset_peer_order(self, peer_id: int) -> None:
        """``peer_id`` restarted (a new instance): take its next packet whatever its
        sequence number (the old instance's numbering means nothing any more)."""
        link = self.links.get(peer_id)
        if link is not None:
            link.reset_order()

    def set_prediction_horizon(self, peer_id: int, horizon_s: float) -> None:
        """Predict what we send to ``peer_id`` this far ahead (its measured one-way delay)."""
        if not math.isfinite(horizon_s) or horizon_s < 0.0:
            raise ValueError(f"horizon_s must be finite and >= 0, got {horizon_s!r}")
        self.horizon_s[peer_id] = horizon_s

    def apply_session(self, new: Session) -> None:
        """Swap in a new scheme and gains live, keeping every state (no jolt: the forces
        change, the positions do not), and engage or release the passivity backstop
        (its observers start from zero energy). Masses, periods, sites and topology must
        not change, nor the move to or from ``centralized`` (who owns the box)."""
        old = self.session
        if (new.site_ids != old.site_ids or new.box != old.box
                or new.control_period_s != old.control_period_s
                or (new.scheme == "centralized") != (old.scheme == "centralized")
                or set(new.peers(self.site_id)) != set(self.peer_ids)):
            raise ValueError("apply_session only changes the scheme and gains of a running site")
        self.session = new
        self.config = new.site(self.site_id)
        self.kfb = new.feedback_gain
        self.kff = new.feedforward_gain if new.uses_feedforward else 0.0
        self.predictive = new.uses_prediction
        self.wall = new.wall
        if not self.centralized:
            for j in self.peer_ids:
                self.gains[j] = new.gains(self.site_id, j)
            if new.passivity != old.passivity:     # the backstop engaged or released
                self.passivity = (SitePassivity(new.passivity, self.peer_ids, self.dt)
                                  if new.passivity.enabled else None)

    # ------------------------------------------------------------------ the tick
    def step(self) -> list[tuple[int, PeerPacket]]:
        """Advance one control period; returns the packets due now, as (dest, packet)."""
        now = self.time_s
        for link in self.links.values():
            link.refresh(now, self.dt)
        if self.has_box:
            self._watch_recovery(now)
            self._box_forces()
            if self.resync.active:      # silent while re-synchronising: peers must not
                out = []                # follow a copy that is on its way back
                self._resync_step(now)
            else:
                out = self._packets(now)
                self._integrate_box()
        else:
            self._client_view()
            out = self._packets(now)
        self._render()
        self.tick += 1
        return out

    def _box_forces(self) -> None:
        bp, bv, hp, hv, half = self.box_pos, self.box_vel, self.hip_pos, self.hip_vel, self.half
        me = self.config
        lf = self.local_force
        if self.push:
            onset, vc = box_face_force(self._local_contact, hp, hv, bp, bv, half,
                                       me.local_stiffness_n_per_m, me.local_damping_n_s_per_m, lf)
            if onset:
                n = [0.0, 0.0, 0.0]
                n[self._local_contact.axis] = self._local_contact.side
                self._impulse.trigger(n, vc)
            self.contact = self._local_contact.touching
        else:
            grasp_force(hp, hv, bp, bv, self._offset[self.site_id],
                        me.local_stiffness_n_per_m, me.local_damping_n_s_per_m, lf)
            self.contact = True
        sf = self.sync_force
        sf[0] = sf[1] = sf[2] = 0.0
        tmp = self._tmp
        tdpa = self.passivity
        if tdpa is not None:
            tdpa.observe_hand(lf, hv)
        self._runaway_guard(bp, bv)
        for j, link in self.links.items():
            pf = self.peer_force[j]
            w = link.weight
            if w == 0.0:
                pf[0] = pf[1] = pf[2] = 0.0
                continue
            cp = link.copy_pos
            dx, dy, dz = cp[0] - bp[0], cp[1] - bp[1], cp[2] - bp[2]
            if link.check_guard(math.sqrt(dx * dx + dy * dy + dz * dz), self.time_s):
                self.guard_trips += 1
            g = self.gains[j]
            # remote user j on the local copy: feedback (eq 5.6) ...
            if self.push:
                box_face_force(self._remote_contact[j], link.hip_pos, link.hip_vel, bp, bv, half,
                               g.user_stiffness_n_per_m, g.user_damping_n_s_per_m, tmp)
            else:
                grasp_force(link.hip_pos, link.hip_vel, bp, bv, self._offset[j],
                            g.user_stiffness_n_per_m, g.user_damping_n_s_per_m, tmp)
            if self.is_hub:
                hub_f = self._hub_user_force[j]
                hub_f[0], hub_f[1], hub_f[2] = -tmp[0], -tmp[1], -tmp[2]
            kfb = self.kfb if self.use_fb else 1.0
            kff, ff = self.kff, link.interaction_force
            ko, bo = g.copy_stiffness_n_per_m, g.copy_damping_n_s_per_m
            cv = link.copy_vel
            if tdpa is None:
                f0 = w * (kfb * tmp[0] + kff * ff[0] + ko * (cp[0] - bp[0]) + bo * (cv[0] - bv[0]))
                f1 = w * (kfb * tmp[1] + kff * ff[1] + ko * (cp[1] - bp[1]) + bo * (cv[1] - bv[1]))
                f2 = w * (kfb * tmp[2] + kff * ff[2] + ko * (cp[2] - bp[2]) + bo * (cv[2] - bv[2]))
            else:
                uf, cf = self._pf, self._cf
                for a in range(3):
                    uf[a] = w * (kfb * tmp[a] + kff * ff[a])
                    cf[a] = w * (ko * (cp[a] - bp[a]) + bo * (cv[a] - bv[a]))
                tdpa.couple(j, uf, cf, bv, link.hip_vel, link.packet.energy, pf)
                f0, f1, f2 = pf[0], pf[1], pf[2]
            pf[0], pf[1], pf[2] = f0, f1, f2
            sf[0] += f0
            sf[1] += f1
            sf[2] += f2
        if self._relayed_contact:
            self._relayed_forces(bp, bv, half, sf)
        # wall (box against the half-space y >= surface)
        depth = self.wall.surface_y_m - (bp[1] - half[1])
        fw = wall_force(depth, bv[1], self.wall.stiffness_n_per_m, self.wall.damping_n_s_per_m)
        self.wall_contact = fw > 0.0
        wf = self.wall_force
        wf[0], wf[1], wf[2] = 0.0, fw, 0.0
        # net force, and the same without the model's damping terms (for eq 5.5)
        fx, nf, b0 = self._f_ex, self.net_force, self.box_damping
        fx[0] = lf[0] + sf[0]
        fx[1] = lf[1] + sf[1]
        fx[2] = lf[2] + sf[2]
        by = b0
        if self.wall_contact:
            fx[1] += self.wall.stiffness_n_per_m * depth
            by = b0 + self.wall.damping_n_s_per_m
        bx = bz = b0
        if tdpa is not None:
            # the variable dampers are damping in eq 5.5's model, not a force to hold
            beta = tdpa.damping_n_s_per_m()
            bx, by, bz = bx + beta, by + beta, bz + beta
            fx[0] += beta * bv[0]
            fx[1] += beta * bv[1]
            fx[2] += beta * bv[2]
        self._damp = (bx, by, bz)
        nf[0] = fx[0] - bx * bv[0]
        nf[1] = fx[1] - by * bv[1]
        nf[2] = fx[2] - bz * bv[2]
        if self.planar:
            nf[2] = fx[2] = 0.0
        if self.force_trend is not None:
            self.force_trend.push(fx)

    def _relayed_forces(self, bp: list[float], bv: list[float], half: Sequence[float],
                        sf: list[float]) -> None:
        """The other leaves' users on this leaf's copy, their hands as the hub relayed
        them, through this site's user gains for the hub (feedback eq 5.6, feedforward)."""
        hub = self.session.relay_via
        link = self.links[hub]
        w = link.weight
        if w == 0.0 or link.packet is None:
            return
        g, tmp, pf = self.gains[hub], self._tmp, self.peer_force[hub]
        for r in link.packet.relayed:
            contact = self._relayed_contact.get(r.site_id)
            if contact is None:
                continue
            if self.push:
                box_face_force(contact, r.hip_pos, r.hip_vel, bp, bv, half,
                               g.user_stiffness_n_per_m, g.user_damping_n_s_per_m, tmp)
            else:
                grasp_force(r.hip_pos, r.hip_vel, bp, bv, self._offset[r.site_id],
                            g.user_stiffness_n_per_m, g.user_damping_n_s_per_m, tmp)
            ff = r.interaction_force
            for a in range(3):
                f = w * (self.kfb * tmp[a] + self.kff * ff[a])
                pf[a] += f
                sf[a] += f

    def _runaway_guard(self, bp: list[float], bv: list[float]) -> None:
        """The couplers must never drive the box away: if it moves faster than any hand
        would, or leaves the workspace, every link trips (see :mod:`.peer`) and the
        site carries on alone (a passive VE) until they fade back in."""
        x0 = self._start
        dx, dy, dz = bp[0] - x0[0], bp[1] - x0[1], bp[2] - x0[2]
        speed2 = bv[0] * bv[0] + bv[1] * bv[1] + bv[2] * bv[2]
        if speed2 > D.RUNAWAY_SPEED_M_PER_S ** 2 or dx * dx + dy * dy + dz * dz > D.RUNAWAY_RADIUS_M ** 2:
            now = self.time_s
            for link in self.links.values():
                if link.weight > 0.0:
                    link.trip(now)
                    self.guard_trips += 1

    # ------------------------------------------------------------------ recovery (safety)
    def _in_reach(self, p: Sequence[float]) -> bool:
        """Inside the workspace and within the engage radius of the start."""
        lim, x0 = self.limits, self._start
        if not in_box(p, lim.workspace_min_m, lim.workspace_max_m):
            return False
        dx, dy, dz = p[0] - x0[0], p[1] - x0[1], p[2] - x0[2]
        return dx * dx + dy * dy + dz * dz <= D.RUNAWAY_RADIUS_M ** 2

    def _usable_peers(self, now: float) -> list[PeerLink]:
        """Peers heard from recently whose copy is within reach."""
        return [ln for ln in self.links.values()
                if ln.packet is not None and now - ln.arrival_s <= ln.silent_after_s
                and self._in_reach(ln.copy_pos)]

    def _split(self, now: float) -> bool:
        """Every usable peer's copy is too far from ours for its link to engage."""
        bp = self.box_pos
        usable = self._usable_peers(now)
        if not usable:
            return False
        for ln in usable:
            cp = ln.copy_pos
            d2 = (cp[0] - bp[0]) ** 2 + (cp[1] - bp[1]) ** 2 + (cp[2] - bp[2]) ** 2
            if d2 <= ln.engage_limit_m ** 2:
                return False
        return True

    def _watch_recovery(self, now: float) -> None:
        """Start re-synchronising when the box left the workspace (at once), or has been
        out of reach of its start or split from every live peer for SPLIT_AFTER_S
        (checked once per 8 ticks: a split is a state of seconds, not of one tick)."""
        if self.resync.active:
            return
        bp, lim = self.box_pos, self.limits
        outside = not in_box(bp, lim.workspace_min_m, lim.workspace_max_m)
        far = False
        if not outside:
            if self.tick % 8:
                return
            x0 = self._start
            dx, dy, dz = bp[0] - x0[0], bp[1] - x0[1], bp[2] - x0[2]
            far = dx * dx + dy * dy + dz * dz > D.RUNAWAY_RADIUS_M ** 2
            if not far and not self._split(now):
                self._away_since_s = None
                return
            if self._away_since_s is None:
                self._away_since_s = now
            if now - self._away_since_s < D.SPLIT_AFTER_S:
                return
        self._away_since_s = None
        start = clamp_into(bp, lim.workspace_min_m, lim.workspace_max_m)
        anchor = start if not (outside or far) else None     # split: our copy votes too
        target, _ = self._recovery_target(now, anchor)
        self.resync.begin(start, target, now, anchor)
        bp[:] = start
        self.box_vel[:] = [0.0, 0.0, 0.0]

    def _recovery_target(self, now: float, anchor: list[float] | None) -> tuple[list[float], list[float]]:
        """The consensus to re-synchronise to: the median of the usable peers' copies
        (and our own vote when split), else the start; its velocity the peers' median."""
        usable = self._usable_peers(now)
        points = [ln.copy_pos for ln in usable]
        if not points:
            return list(self._start), [0.0, 0.0, 0.0]
        vel = consensus([ln.copy_vel for ln in usable])
        if anchor is not None:
            points.append(anchor)
        if self.planar:
            vel[2] = 0.0
        return consensus(points), vel

    def _resync_step(self, now: float) -> None:
        """One period along the re-synchronisation path (replaces the ZOH step)."""
        target, vel = self._recovery_target(now, self.resync.anchor)
        self.resync.pose(now + self.dt, target, vel, self.box_pos, self.box_vel)
        if self.planar:
            self.box_vel[2] = 0.0

    @property
    def recoveries(self) -> int:
        """How many re-synchronisations this site has started."""
        return self.resync.count

    def _integrate_box(self) -> None:
        zoh_step(self.box_pos, self.box_vel, self.net_force, self.mass, self.dt)
        if self.planar:
            self.box_vel[2] = 0.0

    def _client_view(self) -> None:
        """Centralized client: the box is the hub's, as received; the force is the hub's."""
        link = self.links[self.session.hub_id]
        for a in range(3):
            self.box_pos[a] = link.copy_pos[a]
            self.box_vel[a] = link.copy_vel[a]
            self.local_force[a] = -link.user_force[a] * link.weight
        self.contact = link.packet is not None and link.packet.contact

    def _render(self) -> None:
        """Force for the device: the reaction of the local interaction, the wall on the HIP,
        the onset impulse (eq 7.2); clipped to the device's maximum."""
        uf, lf, hp, hv = self.user_force, self.local_force, self.hip_pos, self.hip_vel
        imp = self._impulse.next()
        uf[0] = imp[0] - lf[0]
        uf[1] = imp[1] - lf[1]
        uf[2] = imp[2] - lf[2]
        if self.has_box:
            depth = self.wall.surface_y_m - hp[1]
            fw = wall_force(depth, hv[1], self.wall.stiffness_n_per_m, self.wall.damping_n_s_per_m)
            touching = depth > 0.0
            if touching and not self._hip_wall_touching:
                self._impulse.trigger((0.0, 1.0, 0.0), max(0.0, -hv[1]))
            self._hip_wall_touching = touching
            uf[1] += fw
        mag = math.sqrt(uf[0] * uf[0] + uf[1] * uf[1] + uf[2] * uf[2])
        fmax = self.config.max_force_n
        self.force_clipped = mag > fmax
        if self.force_clipped:
            s = fmax / mag
            uf[0] *= s
            uf[1] *= s
            uf[2] *= s

    # ------------------------------------------------------------------ packets
    def _packets(self, now: float) -> list[tuple[int, PeerPacket]]:
        out: list[tuple[int, PeerPacket]] = []
        for j in self.peer_ids:
            if self.tick % self.period_ticks[j]:
                continue
            pkt = self.make_packet(j, now)
            if self.deadband is not None and not self._deadband_passes(j, pkt, now):
                self._seq[j] -= 1      # not sent: the receiver must see no gap
                continue
            out.append((j, pkt))
        return out

    def _deadband_passes(self, j: int, p: PeerPacket, now: float) -> bool:
        """The perceptual deadband's verdict on a due packet (deadband.py)."""
        uf = self.user_force
        felt = math.sqrt(uf[0] * uf[0] + uf[1] * uf[1] + uf[2] * uf[2])
        return self.deadband[j].should_send(now, p.hip_pos, p.hip_vel, p.copy_pos, p.copy_vel,
                                            p.interaction_force, felt)

    def make_packet(self, dest: int, now: float) -> PeerPacket:
        """The packet for ``dest`` from the state and forces of the current tick."""
        pos, vel = self.box_pos, self.box_vel
        predicted = False
        if self.predictive and self.has_box and not self.resync.active:
            if self.session.force_predictor == "coupled":
                predict_coupled(pos, vel, self._f_ex, mass_kg=self.mass, damping_n_s_per_m=self._damp,
                                springs=self._coupler_springs(), horizon_s=self.horizon_s[dest],
                                out_pos=self.sent_pos, out_vel=self.sent_vel)
            elif self.force_trend is None:
                predict(pos, vel, self._f_ex, mass_kg=self.mass, damping_n_s_per_m=self._damp,
                        horizon_s=self.horizon_s[dest], out_pos=self.sent_pos, out_vel=self.sent_vel)
            else:
                predict_ramp(pos, vel, self._f_ex, self.force_trend.slope(), mass_kg=self.mass,
                             damping_n_s_per_m=self._damp, horizon_s=self.horizon_s[dest],
                             out_pos=self.sent_pos, out_vel=self.sent_vel)
            pos, vel, predicted = self.sent_pos, self.sent_vel, True
        else:
            self.sent_pos[:] = pos
            self.sent_vel[:] = vel
        link = self.links[dest]
        echo_t, hold = -1.0, 0.0
        if link.packet is not None:
            echo_t, hold = link.packet.send_time_s, now - link.arrival_s
        seq = self._seq[dest] = self._seq[dest] + 1
        user_force = _t(self._hub_user_force[dest]) if self.is_hub else (0.0, 0.0, 0.0)
        hip_pos, hip_vel = _t(self.hip_pos), _t(self.hip_vel)
        if self.hand_predictor is not None and self.has_box:
            hip_pos, hip_vel = self._predicted_hand(self.horizon_s[dest])
        return PeerPacket(
            site_id=self.site_id, seq=seq, send_time_s=now,
            hip_pos=hip_pos, hip_vel=hip_vel,
            copy_pos=_t(pos), copy_vel=_t(vel),
            interaction_force=_t(self.local_force), contact=self.contact, predicted=predicted,
            user_force=user_force, echo_time_s=echo_t, echo_hold_s=hold,
            **({"energy": self.passivity.report(dest)} if self.passivity is not None else {}),
            **({"relayed": self._relayed_hands(dest)} if self.relays else {}),
        )

    def _predicted_hand(self, horizon_s: float) -> tuple[Vec3, Vec3]:
        """This user's hand ``horizon_s`` ahead (Ch 9.2): at constant velocity, or
        (``coupled``) keeping its offset from the copy, which moves as eq 5.5 predicts."""
        hp, hv = self.hip_pos, self.hip_vel
        if self.hand_predictor == "velocity":
            return (hp[0] + hv[0] * horizon_s, hp[1] + hv[1] * horizon_s,
                    hp[2] + hv[2] * horizon_s), _t(hv)
        xo, vo = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        predict(self.box_pos, self.box_vel, self._f_ex, mass_kg=self.mass,
                damping_n_s_per_m=self._damp, horizon_s=horizon_s, out_pos=xo, out_vel=vo)
        bp, bv = self.box_pos, self.box_vel
        return (tuple(hp[a] + xo[a] - bp[a] for a in range(3)),      # type: ignore[return-value]
                tuple(hv[a] + vo[a] - bv[a] for a in range(3)))

    def _relayed_hands(self, dest: int) -> tuple[RelayedHand, ...]:
        """The hub's packet to leaf ``dest``: every other leaf's hand as held, ahead by
        this link's horizon at constant velocity when hands are predicted."""
        tau = self.horizon_s[dest] if self.hand_predictor is not None else 0.0
        return tuple(
            RelayedHand(j, (ln.hip_pos[0] + ln.hip_vel[0] * tau, ln.hip_pos[1] + ln.hip_vel[1] * tau,
                            ln.hip_pos[2] + ln.hip_vel[2] * tau),
                        _t(ln.hip_vel), _t(ln.interaction_force))
            for j, ln in self.links.items() if j != dest)

    def _coupler_springs(self) -> tuple[list[float], list[float], list[float]]:
        """Per axis: the stiffness K and damping B of every coupler on the copy now (local
        user, remote users, remote copies; a push contact only along its face normal) and
        Q = Σ K_c·u_c, the pull of their targets moving on at their velocities u_c."""
        ks, bs, qs = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]

        def add(k: float, b: float, target_vel: Sequence[float], axis: int | None) -> None:
            for a in (range(3) if axis is None else (axis,)):
                ks[a] += k
                bs[a] += b
                qs[a] += k * target_vel[a]

        me = self.config
        if not self.push or self._local_contact.touching:
            add(me.local_stiffness_n_per_m, me.local_damping_n_s_per_m, self.hip_vel,
                self._local_contact.axis if self.push else None)
        for j, ln in self.links.items():
            w, g = ln.weight, self.gains[j]
            if w == 0.0:
                continue
            add(w * g.copy_stiffness_n_per_m, w * g.copy_damping_n_s_per_m, ln.copy_vel, None)
            rc = self._remote_contact[j]
            if not self.push or rc.touching:
                add(w * self.kfb * g.user_stiffness_n_per_m, w * self.kfb * g.user_damping_n_s_per_m,
                    ln.hip_vel, rc.axis if self.push else None)
        return ks, bs, qs

    def initial_packet(self) -> PeerPacket:
        """The packet this site would send from its initial state (to seed peers)."""
        return PeerPacket(site_id=self.site_id, seq=0, send_time_s=0.0,
                          hip_pos=_t(self.hip_pos), hip_vel=(0.0, 0.0, 0.0),
                          copy_pos=_t(self.box_pos), copy_vel=(0.0, 0.0, 0.0))

    # ------------------------------------------------------------------ reads
    def snapshot(self) -> SiteSnapshot:
        """A consistent read of this site's VE after the last tick."""
        now = self.time_s
        peers = tuple(
            PeerSnapshot(
                site_id=j, copy_pos=_t(ln.copy_pos), copy_vel=_t(ln.copy_vel),
                hip_pos=_t(ln.hip_pos), weight=ln.weight,
                age_s=ln.age_s(now) if ln.packet is not None else -1.0,
                extrapolating=ln.extrapolating, prediction_horizon_s=self.horizon_s[j],
                coupling_force=_t(self.peer_force[j]),
            )
            for j, ln in self.links.items()
        )
        return SiteSnapshot(
            site_id=self.site_id, tick=self.tick, time_s=now, scheme=self.session.scheme,
            box_pos=_t(self.box_pos), box_vel=_t(self.box_vel),
            hip_pos=_t(self.hip_pos), hip_vel=_t(self.hip_vel),
            user_force=_t(self.user_force), local_force=_t(self.local_force),
            sync_force=_t(self.sync_force), wall_force=_t(self.wall_force),
            contact=self.contact, wall_contact=self.wall_contact,
            force_clipped=self.force_clipped, predicted_pos=_t(self.sent_pos), peers=peers,
        )
