"""``--device sim``: a simulated person at this site, stepped inside the haptic loop.

The engine's :class:`SimulatedHand` (mass mh with arm impedance, eq A.5) follows the
site's own behaviour of the engine's scenarios (:func:`make_behaviours`), and feels the
force the site rendered on the previous tick (the one-sample computation delay of
eq A.6–A.7), exactly as in :class:`server.engine.simulator.Simulator`. The scenarios
play one after another in a loop. Their phase comes from the wall clock (Unix time
modulo the cycle), so separate site processes on one machine (or NTP-synchronised
machines) act out the same scenario at the same moment without talking to each other.
Between scenarios the intent blends over :data:`BLEND_S` by minimum jerk, so the hand
never jumps.
"""

from __future__ import annotations

import time
from typing import Callable, Sequence

from ..engine.scenarios import DEFAULT_DURATION_S, SCENARIOS, make_behaviours, min_jerk
from ..engine.session import Session
from ..engine.users import ZERO3, HandCommand, SimulatedHand

__all__ = ["SimUser", "BLEND_S"]

BLEND_S = 1.0


class SimUser:
    """The simulated hand of ``site_id``, cycling through ``scenarios``."""

    def __init__(self, session: Session, site_id: int, *,
                 scenarios: Sequence[str] = SCENARIOS,
                 clock: Callable[[], float] = time.time) -> None:
        self.site_id = site_id
        self.dt = session.control_period_s
        self.scenarios = tuple(scenarios)
        self.behaviours = [make_behaviours(name, session)[site_id] for name in self.scenarios]
        self.durations = [DEFAULT_DURATION_S[name] for name in self.scenarios]
        self.cycle_s = sum(self.durations)
        self._clock = clock
        self.index, t = self._phase()
        start = self.behaviours[self.index].command(t).intent_position_m
        self.hand = SimulatedHand(mass_kg=session.site(site_id).hand_mass_kg, position_m=start,
                                  control_period_s=self.dt)
        self._cmd = HandCommand(start)
        self._from: HandCommand | None = None
        self._blend_until = 0.0

    @property
    def scenario(self) -> str:
        return self.scenarios[self.index]

    def _phase(self) -> tuple[int, float]:
        """(scenario index, time into it) from the wall clock."""
        t = self._clock() % self.cycle_s
        for k, d in enumerate(self.durations):
            if t < d:
                return k, t
            t -= d
        return len(self.durations) - 1, self.durations[-1]

    def step(self, force_n: Sequence[float]) -> None:
        """Advance the hand one period under the previous command and ``force_n`` (the
        force the site rendered last tick), then pick the next command."""
        self.hand.step(self._cmd, force_n)
        k, t = self._phase()
        if k != self.index:
            self._from, self.index = self._cmd, k
            self._blend_until = self._clock() + BLEND_S
        cmd = self.behaviours[k].command(t)
        if self._from is not None:
            left = self._blend_until - self._clock()
            if left <= 0.0:
                self._from = None
            else:
                cmd = _blend(self._from, cmd, min_jerk(1.0 - left / BLEND_S)[0])
        self._cmd = cmd

    @property
    def position(self) -> list[float]:
        return self.hand.position

    @property
    def velocity(self) -> list[float]:
        return self.hand.velocity


def _blend(a: HandCommand, b: HandCommand, s: float) -> HandCommand:
    def mix(u: Sequence[float], v: Sequence[float]) -> tuple[float, float, float]:
        return (u[0] + s * (v[0] - u[0]), u[1] + s * (v[1] - u[1]), u[2] + s * (v[2] - u[2]))
    return HandCommand(mix(a.intent_position_m, b.intent_position_m),
                       mix(a.intent_velocity_m_per_s or ZERO3, b.intent_velocity_m_per_s),
                       mix(a.exogenous_force_n, b.exogenous_force_n))
