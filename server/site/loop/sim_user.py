"""``--device sim``: a simulated person at this site, stepped inside the haptic loop.

The engine's :class:`SimulatedHand` (mass mh with arm impedance, eq A.5) follows this
site's behaviour in the engine's scenarios (:func:`make_behaviours`) and feels the force
rendered on the previous tick (eq A.6–A.7), as in the simulator. The scenarios play in an
endless cycle whose phase comes from the wall clock, so separate site processes act out
the same scenario at the same moment without talking. Between scenarios the hand moves
around the box (minimum-jerk segments over a ring) to the next start, and each scenario
is acted out where the copies' mean box rests, wherever that is; a box more than
:data:`HOME_M` from home is first pushed back home: ``docs/site.md`` (the simulated user).
"""

from __future__ import annotations

import math
import time
from typing import Callable, Sequence

from ...engine.scenarios import DEFAULT_DURATION_S, SCENARIOS, make_behaviours, min_jerk
from ...engine.session import Session
from ...engine.users import HandCommand, SimulatedHand, arm_impedance
from ...engine.vec import Vec3

__all__ = ["SimUser", "TRANSITION_S", "BACKOFF_M", "HOME_M", "HOMING_S"]

TRANSITION_S = 2.0      # the move between scenarios; each scenario's clock starts after it
BACKOFF_M = 0.03        # the ring round the box passes its corners this far out
HOME_M = 0.1            # a box resting further than this from home is pushed back first
HOMING_S = 4.0          # the way round, the push home and the way to the next start
_ABSOLUTE_Y = frozenset({"push-to-wall"})   # scenarios whose vertical target is the wall


class SimUser:
    """The simulated hand of ``site_id``, cycling through ``scenarios``."""

    def __init__(self, session: Session, site_id: int, *,
                 scenarios: Sequence[str] = SCENARIOS,
                 clock: Callable[[], float] = time.time) -> None:
        self.site_id = site_id
        self.dt = session.control_period_s
        self.initial = session.box.initial_position_m
        self.half = session.box.half_extents_m
        self.scenarios = tuple(scenarios)
        self.behaviours = [make_behaviours(name, session)[site_id] for name in self.scenarios]
        self.durations = [DEFAULT_DURATION_S[name] for name in self.scenarios]
        self.cycle_s = sum(self.durations)
        self._clock = clock
        self.index, t = self._phase()
        self.offset: Vec3 = (0.0, 0.0, 0.0)
        start = self._command(self.index, t).intent_position_m
        me = session.site(site_id)
        k_arm, b_arm = arm_impedance(me.hand_stiffness_n_per_m, me.hand_damping_n_s_per_m)
        self.hand = SimulatedHand(mass_kg=me.hand_mass_kg, position_m=start, control_period_s=self.dt,
                                  stiffness_n_per_m=k_arm, damping_n_s_per_m=b_arm)
        self._cmd = HandCommand(start)
        self._path: list[Vec3] = []
        self._path_t0 = 0.0
        self._path_s = TRANSITION_S
        self.homings = 0

    @property
    def scenario(self) -> str:
        """The scenario being acted out now."""
        return self.scenarios[self.index]

    @property
    def moving_between(self) -> bool:
        """True while the hand travels between two scenarios."""
        return bool(self._path)

    def _phase(self) -> tuple[int, float]:
        """(scenario index, time into it) from the wall clock."""
        t = self._clock() % self.cycle_s
        for k, d in enumerate(self.durations):
            if t < d:
                return k, t
            t -= d
        return len(self.durations) - 1, self.durations[-1]

    def _command(self, k: int, t: float) -> HandCommand:
        """Scenario k at ``t`` s into its slot, shifted to where the box was when it
        began: its own clock starts once the move between scenarios (TRANSITION_S, the
        same at every site) is over."""
        c = self.behaviours[k].command(max(0.0, t - TRANSITION_S))
        o, p = self.offset, c.intent_position_m
        return HandCommand((p[0] + o[0], p[1] + o[1], p[2] + o[2]),
                           c.intent_velocity_m_per_s, c.exogenous_force_n)

    def _start_scenario(self, k: int, box_pos: Sequence[float]) -> None:
        """Anchor the new scenario on the box wherever it rests (in the plane; a wall
        scenario keeps its height) and plan the way there, round the box. A box more than
        :data:`HOME_M` from home is pushed home first, and the scenario played there."""
        p = self._cmd.intent_position_m
        self.index = k
        self._path_t0 = self._clock()
        home = self.initial
        away = (box_pos[0] - home[0], box_pos[1] - home[1])
        far = math.hypot(*away)
        if far > HOME_M:
            self.homings += 1
            self.offset = (0.0, 0.0, 0.0)
            target = self._command(k, 0.0).intent_position_m
            # round the box to its far side, push it home along the line, then on round
            u = (away[0] / far, away[1] / far)
            reach = max(self.half[0], self.half[1]) + BACKOFF_M
            behind = (box_pos[0] + u[0] * reach, box_pos[1] + u[1] * reach, p[2])
            face = min(self.half[a] / abs(u[a]) for a in range(2) if abs(u[a]) > 1e-9)
            pushed = (home[0] + u[0] * face, home[1] + u[1] * face, p[2])   # on the home face
            to_behind = self._waypoints(p, behind, box_pos)
            onward = self._waypoints(pushed, target, home)
            self._path = to_behind + onward
            self._path_s = HOMING_S
            return
        dx = box_pos[0] - home[0]
        dy = 0.0 if self.scenarios[k] in _ABSOLUTE_Y else box_pos[1] - home[1]
        self.offset = (dx, dy, 0.0)
        self._path = self._waypoints(p, self._command(k, 0.0).intent_position_m, box_pos)
        self._path_s = TRANSITION_S

    def _waypoints(self, p: Vec3, target: Vec3, box: Sequence[float]) -> list[Vec3]:
        """p → straight out from the box's centre onto a ring round it → along the ring
        → straight in to ``target``. The ring is the ellipse through the corners of the
        box grown by BACKOFF_M (so all of it is outside the box); moving along a ray from
        the centre only ever leaves, or only ever enters, the box."""
        ax, ay = (math.sqrt(2.0) * (self.half[a] + BACKOFF_M) for a in range(2))

        def angle(q: Vec3) -> float:
            return math.atan2((q[1] - box[1]) / ay, (q[0] - box[0]) / ax)

        def ring(theta: float) -> Vec3:
            return (box[0] + ax * math.cos(theta), box[1] + ay * math.sin(theta), p[2])

        def outward(q: Vec3, theta: float) -> Vec3:
            """The ring point on ``q``'s ray if ``q`` is inside the ring, else ``q``."""
            inside = ((q[0] - box[0]) / ax) ** 2 + ((q[1] - box[1]) / ay) ** 2 < 1.0
            return ring(theta) if inside else q

        a0, a1 = angle(p), angle(target)
        turn = (a1 - a0 + math.pi) % (2.0 * math.pi) - math.pi        # the shorter way round
        steps = max(1, math.ceil(abs(turn) / (math.pi / 4)))
        out = [p, outward(p, a0)]
        out += [ring(a0 + turn * i / steps) for i in range(1, steps)]
        out += [outward(target, a1), target]
        return out

    def _along_path(self) -> HandCommand:
        segs = len(self._path) - 1
        seg_s = self._path_s / segs
        u = (self._clock() - self._path_t0) / seg_s
        if u >= segs:
            end = self._path[-1]
            self._path = []
            return HandCommand(end)
        k = int(u)
        s, ds = min_jerk(u - k)
        a, b = self._path[k], self._path[k + 1]
        return HandCommand(tuple(a[i] + s * (b[i] - a[i]) for i in range(3)),   # type: ignore[arg-type]
                           tuple(ds * (b[i] - a[i]) / seg_s for i in range(3)))  # type: ignore[arg-type]

    def step(self, force_n: Sequence[float], box_pos: Sequence[float] | None = None) -> None:
        """Advance the hand one period under the previous command and ``force_n`` (the
        force the site rendered last tick), then pick the next command. ``box_pos``:
        where the box is (to anchor the next scenario and go round it on the way)."""
        self.hand.step(self._cmd, force_n)
        k, t = self._phase()
        if k != self.index:
            self._start_scenario(k, box_pos if box_pos is not None else self.initial)
        self._cmd = self._along_path() if self._path else self._command(k, t)

    @property
    def position(self) -> list[float]:
        """The hand's position (m), a list mutated in place."""
        return self.hand.position

    @property
    def velocity(self) -> list[float]:
        """The hand's velocity (m/s), a list mutated in place."""
        return self.hand.velocity
