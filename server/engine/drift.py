"""Round trips that drift during a run: ramps and steps of every link's delay, and what
the sites measure of them.

A :class:`DriftProfile` is the round trip against time, piecewise linear through
(time, round trip) points (two points at one time make a step). :class:`DriftingRun`
steps a :class:`~.simulator.Simulator` with every channel's one-way delay set from the
profile each packet period (half the round trip each way; packets already in flight
keep their arrival, so a falling delay reorders them, as a real path does). Each site
measures each link's round trip from its packets' echoes (receive time − echoed send
time − the peer's hold), keeps the lowest of the last few samples (queueing only makes
samples late), and its predictor's horizon follows half of it at a bounded slew, as a
live site's horizon does. A controller called every tick may change sessions (a gain
schedule). Pure: no clock, no I/O.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from .errors import CohapticError
from .simulator import Simulator
from .trace import TraceRecorder

__all__ = ["HORIZON_SLEW_S_PER_S", "RTT_WINDOW", "DriftProfile", "DriftingRun", "RttMeter"]

HORIZON_SLEW_S_PER_S = 0.005   # a live site's horizon moves at most 5 ms per second
RTT_WINDOW = 16                # samples kept per link (two packet periods' worth of jitter)


@dataclass(frozen=True)
class DriftProfile:
    """Round trip (s) against time (s): linear between points, held outside them."""

    times_s: tuple[float, ...]
    rtts_s: tuple[float, ...]

    def __post_init__(self) -> None:
        if not self.times_s or len(self.times_s) != len(self.rtts_s):
            raise CohapticError("--drift: needs at least one TIME:RTT point")
        for t, r in zip(self.times_s, self.rtts_s):
            if not (math.isfinite(t) and math.isfinite(r)) or t < 0 or r < 0:
                raise CohapticError(f"--drift: times and round trips must be finite and >= 0, "
                                    f"got {t:g} s : {r * 1e3:g} ms")
        if any(b < a for a, b in zip(self.times_s, self.times_s[1:])):
            raise CohapticError("--drift: times must not decrease")

    def rtt_s(self, t_s: float) -> float:
        """The round trip at ``t_s``; at a step, the later value."""
        ts, rs = self.times_s, self.rtts_s
        if t_s <= ts[0]:
            return rs[0]
        k = bisect.bisect_right(ts, t_s)
        if k >= len(ts):
            return rs[-1]
        t_a, t_b = ts[k - 1], ts[k]
        if t_b == t_a:
            return rs[k]
        u = (t_s - t_a) / (t_b - t_a)
        return rs[k - 1] + u * (rs[k] - rs[k - 1])

    @property
    def peak_s(self) -> float:
        """The largest round trip of the profile."""
        return max(self.rtts_s)

    @staticmethod
    def parse(text: str, duration_s: float) -> DriftProfile:
        """``80,480,80`` (ms, evenly spread over ``duration_s``) or explicit
        ``TIME_S:RTT_MS`` points, ``0:80,30:80,30:480`` (a step at 30 s)."""
        parts = [p.strip() for p in text.split(",") if p.strip()]
        if not parts:
            raise CohapticError("--drift: expected RTT_MS,RTT_MS,... or TIME_S:RTT_MS,...")
        try:
            if all(":" in p for p in parts):
                pts = [tuple(float(x) for x in p.split(":")) for p in parts]
                if any(len(p) != 2 for p in pts):
                    raise ValueError
                times, rtts = [p[0] for p in pts], [p[1] for p in pts]
            elif not any(":" in p for p in parts):
                rtts = [float(p) for p in parts]
                n = max(1, len(rtts) - 1)
                times = [duration_s * k / n for k in range(len(rtts))]
            else:
                raise ValueError
        except ValueError:
            raise CohapticError(f"--drift {text!r}: expected RTT_MS,RTT_MS,... or "
                                "TIME_S:RTT_MS,... (not both)") from None
        return DriftProfile(tuple(times), tuple(r / 1e3 for r in rtts))


class RttMeter:
    """One link's measured round trip: the lowest of the last :data:`RTT_WINDOW` echoes."""

    __slots__ = ("_last_seq", "samples")

    def __init__(self) -> None:
        self.samples: deque[float] = deque(maxlen=RTT_WINDOW)
        self._last_seq = -1

    def observe(self, seq: int, echo_time_s: float, echo_hold_s: float, arrival_s: float) -> None:
        """Take the newest packet's echo (once per packet; none before it echoes one)."""
        if seq == self._last_seq or echo_time_s <= 0.0:
            return      # nothing echoed yet, or the echo of the seeded initial state
        self._last_seq = seq
        rtt = arrival_s - echo_time_s - echo_hold_s
        if math.isfinite(rtt) and rtt >= 0.0:
            self.samples.append(rtt)

    @property
    def rtt_s(self) -> float | None:
        """The estimate, or None before any sample."""
        return min(self.samples) if self.samples else None


class Controller(Protocol):
    """Called every tick with the run and every link's measured round trip (updated
    every packet period)."""

    def __call__(self, run: DriftingRun, measured_s: dict[tuple[int, int], float]) -> None: ...


class DriftingRun:
    """A simulator whose links' delays follow ``profile``; see the module docstring."""

    def __init__(self, sim: Simulator, profile: DriftProfile, *,
                 controller: Controller | Callable[..., None] | None = None,
                 follow_horizon: bool = True) -> None:
        self.sim = sim
        self.profile = profile
        self.controller = controller
        self.follow_horizon = follow_horizon
        s = sim.session
        self.period_ticks = max(1, round(s.links[0].packet_period_s / s.control_period_s))
        self.meters = {(i, j): RttMeter() for i, site in sim.sites.items() for j in site.peer_ids}
        self.rtt_trace: list[tuple[float, float, float]] = []   # (t, true rtt, max measured)

    @property
    def time_s(self) -> float:
        """Simulated time."""
        return self.sim.tick * self.sim.dt

    def set_rtt(self, rtt_s: float) -> None:
        """Every channel's one-way delay to half ``rtt_s`` (whole control periods)."""
        dt = self.sim.dt
        one_way = max(1, round(rtt_s / 2.0 / dt)) * dt
        for ch in self.sim.channels.values():
            if ch.config.one_way_delay_s != one_way:
                ch.config = dataclasses.replace(ch.config, one_way_delay_s=one_way)
                ch.base_ticks = round(one_way / dt)

    def _measure(self) -> dict[tuple[int, int], float]:
        out = {}
        for (i, j), meter in self.meters.items():
            link = self.sim.sites[i].links[j]
            p = link.packet
            if p is not None:
                meter.observe(p.seq, p.echo_time_s, p.echo_hold_s, link.arrival_s)
            r = meter.rtt_s
            if r is not None:
                out[(i, j)] = r
                if self.follow_horizon:
                    site = self.sim.sites[i]
                    h = site.horizon_s[j]
                    step = HORIZON_SLEW_S_PER_S * self.period_ticks * self.sim.dt
                    site.set_prediction_horizon(j, max(0.0, h + min(step, max(-step, r / 2 - h))))
        return out

    def run(self, duration_s: float, *, record: bool = True) -> TraceRecorder:
        """Step for ``duration_s``; the trace (see :meth:`Simulator.run`)."""
        sim = self.sim
        n = int(round(duration_s / sim.dt))
        rec = TraceRecorder(sim.session.site_ids, n if record else 0)
        sites = [sim.sites[i] for i in sim.session.site_ids]
        measured: dict[tuple[int, int], float] = {}
        for k in range(n):
            if sim.tick % self.period_ticks == 0:
                true_rtt = self.profile.rtt_s(self.time_s)
                self.set_rtt(true_rtt)
                measured = self._measure()
                self.rtt_trace.append((self.time_s, true_rtt, max(measured.values(), default=math.nan)))
            if self.controller is not None:
                self.controller(self, measured)
            sim.step()
            if record:
                rec.record(sim.tick * sim.dt, sites)
            if k % 100 == 0:
                reason = sim.diverged()
                if reason:
                    sim.aborted = reason
                    break
        return rec
