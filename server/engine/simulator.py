"""The deterministic multi-site simulator: every site at Tc, packets through channels.

Each tick k: packets due at k are delivered; every simulated hand's state is given to
its site as the HIP sample; every site steps (forces, packets, ZOH); packets go into the
channel of their link direction; every hand then advances one period under the force
its site rendered on the *previous* tick and its person's command of the previous tick
(the one-sample computation delay of eq A.6–A.7, so the simulator and the multi-rate
linear model describe one and the same discrete system). Nothing reads a clock; a seed
fixes every random draw, so two runs with one seed give identical traces.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
import random
from dataclasses import dataclass, field
from typing import Mapping

from .channel import Channel
from .metrics import WORKSPACE_LIMIT_M, RunMetrics, compute_metrics
from .packet import PeerPacket, RelayedHand
from .scenarios import DEFAULT_DURATION_S, face_contact, make_behaviours
from .session import Session
from .environment import SiteVE
from .trace import TraceRecorder
from .users import ZERO3, Behaviour, HandCommand, SimulatedHand, arm_impedance

__all__ = ["Simulator", "SimulationResult", "run_scenario", "USER_MODELS"]

USER_MODELS = ("impedance", "linear")


@dataclass
class SimulationResult:
    session: Session
    scenario: str
    seed: int
    trace: TraceRecorder
    metrics: RunMetrics
    sim_seconds: float
    wall_seconds: float
    channel_stats: dict[str, dict[str, int]] = field(default_factory=dict)
    guard_trips: dict[int, int] = field(default_factory=dict)   # sync guard trips per site
    passivity_dissipated_j: float | None = None   # passivity backstop on: energy it took out

    def summary(self) -> dict:
        """The ``cohaptic simulate --json`` object (finite numbers only)."""
        m = self.metrics
        return {
            "session": self.session.name,
            "scheme": self.session.scheme,
            "scenario": self.scenario,
            "sites": list(self.session.site_ids),
            "seed": self.seed,
            "rtt_ms": {f"{ln.a}-{ln.b}": round(ln.rtt_s * 1e3, 3) for ln in self.session.links},
            "rms_discrepancy_m": m.rms_discrepancy_m,
            "peak_discrepancy_m": m.peak_discrepancy_m,
            "final_discrepancy_m": m.final_discrepancy_m,
            "rms_user_force_n": m.rms_user_force_n,
            "stable": m.stable,
            "stability_reason": m.reason,
            "sim_seconds": self.sim_seconds,
            "wall_seconds": self.wall_seconds,
            "realtime_factor": self.sim_seconds / self.wall_seconds if self.wall_seconds > 0 else 0.0,
            "channels": self.channel_stats,
            "guard_trips": {str(i): n for i, n in self.guard_trips.items()},
            "packets_sent": sum(c["sent"] for c in self.channel_stats.values()),
            **({"passivity_dissipated_j": self.passivity_dissipated_j}
               if self.passivity_dissipated_j is not None else {}),
        }


class Simulator:
    """Sites, simulated hands and channels of one session, stepped together."""

    def __init__(
        self,
        session: Session,
        behaviours: Mapping[int, Behaviour],
        *,
        user_model: str = "impedance",
        seed: int = 0,
        hand_start: Mapping[int, tuple[float, float, float]] | None = None,
        grasp_offsets: Mapping[int, tuple[float, float, float]] | None = None,
    ) -> None:
        if user_model not in USER_MODELS:
            raise ValueError(f"unknown user model {user_model!r}; choose one of {USER_MODELS}")
        self.session = session
        self.dt = session.control_period_s
        self.behaviours = dict(behaviours)
        self.tick = 0
        ids = session.site_ids
        start = {i: (hand_start or {}).get(i) or self.behaviours[i].command(0.0).intent_position_m
                 for i in ids}
        self.hands: dict[int, SimulatedHand] = {}
        for i in ids:
            cfg = session.site(i)
            mh = cfg.hand_mass_kg
            k_arm, b_arm = arm_impedance(cfg.hand_stiffness_n_per_m, cfg.hand_damping_n_s_per_m)
            self.hands[i] = (SimulatedHand.linear(mass_kg=mh, position_m=start[i], control_period_s=self.dt)
                             if user_model == "linear"
                             else SimulatedHand(mass_kg=mh, position_m=start[i], control_period_s=self.dt,
                                                stiffness_n_per_m=k_arm, damping_n_s_per_m=b_arm))
        self.sites: dict[int, SiteVE] = {
            i: SiteVE(session, i, hip_pos=start[i], grasp_offsets=grasp_offsets) for i in ids
        }
        # Every site starts from the agreed initial state of the others (delay lines at rest).
        initial = {i: s.initial_packet() for i, s in self.sites.items()}
        hub = session.relay_via
        if hub is not None:     # a relaying hub starts out holding every leaf's hand
            initial[hub] = dataclasses.replace(initial[hub], relayed=tuple(
                RelayedHand(j, initial[j].hip_pos, initial[j].hip_vel) for j in ids if j != hub))
        for i, s in self.sites.items():
            for j in s.peer_ids:
                s.links[j].seed(initial[j], 0.0)
        rng = random.Random(seed)
        self.channels: dict[tuple[int, int], Channel] = {}
        for i, s in self.sites.items():
            for j in s.peer_ids:
                ch_cfg = session.link(i, j).channel_from(i)
                self.channels[(i, j)] = Channel(ch_cfg, self.dt, random.Random(rng.getrandbits(64)))
        self._inflight: list[tuple[int, int, int, PeerPacket]] = []
        self._order = 0
        self._prev_cmd: dict[int, HandCommand] = {i: HandCommand(start[i]) for i in ids}
        self._prev_force: dict[int, tuple[float, float, float]] = {i: ZERO3 for i in ids}
        self.aborted = ""
        self._members = [
            (i, self.sites[i], self.hands[i], self.behaviours[i],
             {j: self.channels[(i, j)] for j in self.sites[i].peer_ids})
            for i in ids
        ]

    def step(self) -> None:
        """One control period of every site, with the channels' deliveries due now."""
        k = self.tick
        inflight = self._inflight
        sites = self.sites
        while inflight and inflight[0][0] <= k:
            _, _, dest, pkt = heapq.heappop(inflight)
            sites[dest].receive(pkt)
        # Each site's HIP already holds its hand at tick k (set at the end of tick k-1,
        # or by the constructor for k = 0).
        for i, site, hand, behaviour, channels in self._members:
            for dest, pkt in site.step():
                for arrival in channels[dest].transmit(k):
                    self._order += 1
                    heapq.heappush(inflight, (arrival, self._order, dest, pkt))
        t = k * self.dt
        prev_cmd, prev_force = self._prev_cmd, self._prev_force
        for i, site, hand, behaviour, _ in self._members:
            hand.step(prev_cmd[i], prev_force[i])
            prev_cmd[i] = behaviour.command(t)
            uf = site.user_force
            prev_force[i] = (uf[0], uf[1], uf[2])
            site.set_hip(hand.position, hand.velocity)   # the site's state, all at k+1
        self.tick = k + 1

    def diverged(self) -> str:
        """Non-empty reason if the state is no longer physical (stop the run cleanly)."""
        for i, s in self.sites.items():
            for c in (*s.box_pos, *s.box_vel, *self.hands[i].position, *self.hands[i].velocity):
                if not math.isfinite(c):
                    return f"site {i}: non-finite state"
            # Only the box is bounded: a pure-mass (linear) hand that lets go of the box
            # drifts freely forever, which is the model, not an instability.
            for c in s.box_pos:
                if abs(c) > 10 * WORKSPACE_LIMIT_M:
                    return f"site {i}: box beyond {10 * WORKSPACE_LIMIT_M:g} m"
        return ""

    def run(self, duration_s: float, *, record: bool = True) -> TraceRecorder:
        """Step for ``duration_s`` and return the trace (empty with ``record=False``)."""
        n = int(round(duration_s / self.dt))
        rec = TraceRecorder(self.session.site_ids, n if record else 0)
        sites = [self.sites[i] for i in self.session.site_ids]
        for k in range(n):
            self.step()
            if record:
                rec.record(self.tick * self.dt, sites)
            if k % 100 == 0:
                reason = self.diverged()
                if reason:
                    self.aborted = reason
                    break
        return rec

    def channel_stats(self) -> dict[str, dict[str, int]]:
        """Per directed channel: packets sent, dropped and duplicated."""
        return {f"{i}->{j}": {"sent": c.sent, "dropped": c.dropped, "duplicated": c.duplicated}
                for (i, j), c in self.channels.items()}


def run_scenario(session: Session, scenario: str, *, duration_s: float | None = None,
                 seed: int = 0, user_model: str = "impedance") -> SimulationResult:
    """Simulate ``scenario`` and compute its metrics (``cohaptic simulate``).

    ``wall_seconds`` is left 0: the engine reads no clock; callers that time it set it.
    """
    behaviours = make_behaviours(scenario, session)
    offsets = {i: face_contact(session, i).offset_m for i in session.site_ids}
    sim = Simulator(session, behaviours, user_model=user_model, seed=seed, grasp_offsets=offsets)
    duration = duration_s if duration_s is not None else DEFAULT_DURATION_S[scenario]
    trace = sim.run(duration)
    ids = session.site_ids
    trips = {i: sum(ln.guard_trips for ln in site.links.values()) for i, site in sim.sites.items()}
    metrics = compute_metrics([trace.positions("box", i) for i in ids],
                              [trace.positions("force", i) for i in ids],
                              mass_kg=session.box.mass_kg, dt_s=session.control_period_s,
                              aborted=sim.aborted, guard_trips=sum(trips.values()))
    dissipated = (sum(s.passivity.dissipated_j for s in sim.sites.values() if s.passivity)
                  if session.passivity.enabled else None)
    return SimulationResult(session, scenario, seed, trace, metrics, trace.rows * sim.dt, 0.0,
                            sim.channel_stats(), trips, dissipated)
