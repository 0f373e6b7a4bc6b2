"""The delay-aware prediction horizon as a pure controller (thesis Ch 9.2, eq. 5.5).

Each link's horizon starts at the configured one-way delay and follows the *measured* one
(half the low percentile of recent RTTs) at a bounded slew, once enough samples exist; a
stalled process (its own timers late) holds every horizon while the polluted samples age
out. No clock or I/O here: ``bridge.py`` feeds times and link statistics in and posts
what comes out. Why a low percentile, slowly: see ``docs/bridge.md``.
"""

from __future__ import annotations

import math

__all__ = ["MIN_RTT_SAMPLES", "MAX_HORIZON_S", "HORIZON_DEADBAND_S", "HORIZON_SLEW_S_PER_S",
           "STALL_S", "STALL_HOLD_S", "next_horizon_s", "HorizonController", "StallHold"]

MIN_RTT_SAMPLES = 8             # before the measured delay may drive the predictor
MAX_HORIZON_S = 1.0
HORIZON_DEADBAND_S = 0.25e-3    # don't post a new horizon for less than this change
HORIZON_SLEW_S_PER_S = 0.005    # the horizon moves at most 5 ms per second
STALL_S = 0.1                   # a periodic task this late: the event loop stalled
STALL_HOLD_S = 2.0              # then hold the horizons while the polluted samples age out


def next_horizon_s(current_s: float, target_s: float, dt_s: float, *,
                   slew_s_per_s: float = HORIZON_SLEW_S_PER_S,
                   max_s: float = MAX_HORIZON_S) -> float:
    """One slew-limited step of the prediction horizon toward the measured delay, in
    ``[0, max_s]``: the horizon changes by at most ``slew_s_per_s · dt_s``."""
    if not (math.isfinite(current_s) and math.isfinite(target_s) and math.isfinite(dt_s)):
        raise ValueError(f"horizon step needs finite values, got {current_s!r}, {target_s!r}, "
                         f"{dt_s!r}")
    step = slew_s_per_s * max(dt_s, 0.0)
    h = current_s + min(step, max(-step, target_s - current_s))
    return min(max_s, max(0.0, h))


class HorizonController:
    """One link's horizon: ``None`` until the measurement first drives it (the configured
    delay is in use), then the last value posted."""

    __slots__ = ("horizon_s",)

    def __init__(self) -> None:
        self.horizon_s: float | None = None

    @property
    def measured(self) -> bool:
        """True once the measured delay has driven the horizon."""
        return self.horizon_s is not None

    def in_use_s(self, configured_s: float) -> float:
        """The horizon the predictor uses now: the posted one, else the configured delay."""
        return configured_s if self.horizon_s is None else self.horizon_s

    def step(self, rtt_low_s: float, rtt_samples: int, configured_s: float,
             dt_s: float) -> float | None:
        """Advance by ``dt_s`` toward half the low-percentile RTT; the new horizon when it
        should be posted to the predictor, else ``None`` (too few or insane samples, or a
        change below :data:`HORIZON_DEADBAND_S`)."""
        target = rtt_low_s / 2.0
        if rtt_samples < MIN_RTT_SAMPLES or not math.isfinite(target) or target < 0.0:
            return None
        h = next_horizon_s(self.in_use_s(configured_s), target, dt_s)
        if self.horizon_s is None or abs(h - self.horizon_s) >= HORIZON_DEADBAND_S:
            self.horizon_s = h
            return h
        return None


class StallHold:
    """Detects a late periodic wake-up (the process stalled) and says whether horizons
    must be held: stalls and queueing only make RTT samples late, never early."""

    __slots__ = ("period_s", "hold_until_s", "stalls", "_woke_s")

    def __init__(self, period_s: float, now_s: float) -> None:
        self.period_s = period_s
        self.hold_until_s = -math.inf
        self.stalls = 0
        self._woke_s = now_s

    def restart(self, now_s: float) -> None:
        """Start timing wake-ups afresh at ``now_s`` (the periodic task (re)started)."""
        self._woke_s = now_s

    def wake(self, now_s: float) -> tuple[float, float]:
        """Record a wake-up at ``now_s``; ``(dt_s, late_s)``: time since the last wake-up and,
        if this wake-up was a stall, by how much it was late (else 0)."""
        dt, self._woke_s = now_s - self._woke_s, now_s
        late = 0.0
        if dt > self.period_s + STALL_S:
            self.hold_until_s = now_s + STALL_HOLD_S
            self.stalls += 1
            late = dt - self.period_s
        return dt, late

    def holding(self, now_s: float) -> bool:
        """True while horizons are held after a stall."""
        return now_s < self.hold_until_s

    def step_dt_s(self, dt_s: float) -> float:
        """The ``dt`` a horizon step may use: at most two periods, so a late wake-up does
        not turn into a jump."""
        return min(dt_s, 2 * self.period_s)
