"""The haptic loop's clock: absolute deadlines at Tc, an optional spin, lateness statistics.

:class:`Deadlines` sleeps until each deadline ``t0 + k·Tc``; a spin of the last part is off
by default (on a shared machine its CPU is the other loops' lateness: docs/site.md).
Deadlines sit at a phase of the period (:func:`loop_phase_s`) so the sites of one machine
wake in turn. A loop held up steps its missed ticks back to back (each counted late), so
``tick × Tc`` keeps to the wall clock its peers measure delays against; only beyond
:data:`RESYNC_S` behind does it re-base. :class:`LatenessStats` summarises lateness per
window and since the start; the process's OS scheduling is :mod:`cohaptic.site.scheduling`.
"""

from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np

__all__ = ["Deadlines", "LatenessStats", "RESYNC_S", "DEFAULT_SPIN_S", "WINDOW_TICKS", "LATE_S",
           "PHASE_SLOTS", "loop_phase_s"]

RESYNC_S = 1.0              # further behind than this: re-base the deadlines
DEFAULT_SPIN_S = 0.0         # no busy-wait before a deadline (COHAPTIC_LOOP_SPIN_US sets one)
PHASE_SLOTS = 4              # a period's phase slots: sites 1, 2, 3 in slots 0, 1, 2
WINDOW_TICKS = 1000
LATE_S = 0.001              # a tick this late counts as late
_HIST_BIN_S = 1e-5          # since-start lateness histogram: 10 µs bins ...
_HIST_BINS = 5000           # ... up to 50 ms (then one overflow bin)
_SPIN_STEP_S = 2e-6         # adaptive spin: quantile estimator step ...
_SPIN_MIN_S = 2e-5          # ... floor ...
_SPIN_MARGIN_S = 1e-5       # ... and margin over the p95 sleep overshoot


class Deadlines:
    """Absolute deadlines every ``dt`` s: :meth:`wait` returns at the next one.

    With ``phase_s`` the deadlines sit at that phase of the period on ``clock``'s own
    scale (``t ≡ phase_s mod dt``); ``time.perf_counter`` is CLOCK_MONOTONIC on Linux,
    one clock for every process of the machine, so loops given different phases
    (:func:`loop_phase_s`) wake in turn instead of competing for a core at one instant.
    """

    def __init__(self, dt: float, spin_max_s: float,
                 clock: Callable[[], float] = time.perf_counter,
                 phase_s: float | None = None) -> None:
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"Deadlines: period {dt!r} s must be finite and > 0")
        if phase_s is not None and not (0.0 <= phase_s < dt):      # NaN fails too
            raise ValueError(f"Deadlines: phase {phase_s!r} s must be in [0, {dt:g}) s")
        self.dt = dt
        self.phase_s = phase_s
        self.spin_max_s = spin_max_s
        self.spin_s = self._q95 = spin_max_s
        self.clock = clock
        self.t0 = self._at_phase(clock() + dt)
        self.k = 0                  # index of the next deadline
        self.resyncs = 0

    def _at_phase(self, t: float) -> float:
        """The first instant at or after ``t`` on the phase (``t`` itself without one)."""
        if self.phase_s is None:
            return t
        return t + (self.phase_s - t) % self.dt

    def wait(self) -> tuple[float, float]:
        """Sleep, then spin, until deadline ``k``; ``(woke, lateness_s)``. A wake-up more
        than :data:`RESYNC_S` late re-bases the deadlines on the same phase (counted in
        ``resyncs``)."""
        clock = self.clock
        deadline = self.t0 + self.k * self.dt
        wait = deadline - clock()
        spin = self.spin_s
        if wait > spin:
            time.sleep(wait - spin)
            if self.spin_max_s > 0.0:
                self._adapt_spin(clock() - (deadline - spin))
        while clock() < deadline:
            pass
        woke = clock()
        late = woke - deadline
        if late > RESYNC_S:
            self.resyncs += 1
            self.t0 = self._at_phase(woke) - self.k * self.dt
        self.k += 1
        return woke, late

    def _adapt_spin(self, over: float) -> None:
        """A running p95 of the sleep's overshoot (a stochastic quantile estimate): spin
        just that long, so a quiet machine spins little and a busy one up to spin_max_s."""
        q95 = self._q95 + _SPIN_STEP_S * (0.95 if over > self._q95 else -0.05)
        self._q95 = min(self.spin_max_s, max(_SPIN_MIN_S, q95))
        self.spin_s = min(self.spin_max_s, self._q95 + _SPIN_MARGIN_S)


def loop_phase_s(slot: int, dt: float) -> float:
    """The phase of a loop's deadlines in the period ``dt``: slot ``k`` (a site's id; the
    bench's bare loop takes 4) wakes ``((k - 1) mod 4)/4`` of a period after slot 1, so
    three sites on one machine never start their ticks together (each tick is a few
    tens of µs; the cores are shared)."""
    return ((slot - 1) % PHASE_SLOTS) * dt / PHASE_SLOTS


class LatenessStats:
    """Per-window (sorted samples) and since-start (10 µs histogram) lateness summary.

    The since-start totals skip the first ``warmup_windows`` windows (process start-up:
    imports, page faults), so they describe the loop in its steady state.
    """

    def __init__(self, warmup_windows: int = 1) -> None:
        self.warmup_windows = warmup_windows
        self.windows = 0
        self.window = [0.0] * WINDOW_TICKS
        self.work = [0.0] * WINDOW_TICKS
        self.n = 0
        self.hist = np.zeros(_HIST_BINS + 1, dtype=np.int64)
        self.total_max_s = 0.0
        self.total_late = 0
        self.window_started = time.perf_counter()
        self.summary: dict[str, float] = {}

    def add(self, lateness_s: float, work_s: float) -> bool:
        """Record one tick; True when a window is complete (call :meth:`summarise`)."""
        self.window[self.n] = lateness_s
        self.work[self.n] = work_s
        self.n += 1
        if self.windows < self.warmup_windows:
            return self.n == WINDOW_TICKS
        b = int(lateness_s / _HIST_BIN_S)
        self.hist[b if 0 <= b < _HIST_BINS else (_HIST_BINS if b >= 0 else 0)] += 1
        if lateness_s > self.total_max_s:
            self.total_max_s = lateness_s
        if lateness_s > LATE_S:
            self.total_late += 1
        return self.n == WINDOW_TICKS

    def summarise(self, now: float) -> dict[str, float]:
        """Close the window at ``now``: rate, late ticks and lateness percentiles (ms) of
        the window, and the since-start percentiles (upper bin edges)."""
        w = sorted(self.window)
        work = sorted(self.work)
        n = len(w)
        elapsed = now - self.window_started
        cum = np.cumsum(self.hist)
        total = int(cum[-1])
        self.windows += 1

        def q(p: float) -> float:
            if total == 0:
                return 0.0
            k = int(np.searchsorted(cum, p * total, side="left"))
            return (k + 1) * _HIST_BIN_S * 1e3     # upper edge of the bin, ms

        self.summary = {
            "rate_hz": n / elapsed if elapsed > 0 else 0.0,
            "late_ticks": float(sum(1 for x in w if x > LATE_S)),
            "lateness_p50_ms": w[n // 2] * 1e3,
            "lateness_p99_ms": w[min(n - 1, int(0.99 * n))] * 1e3,
            "lateness_p999_ms": w[min(n - 1, int(0.999 * n))] * 1e3,
            "lateness_max_ms": w[-1] * 1e3,
            "total_p50_ms": q(0.5), "total_p99_ms": q(0.99), "total_p999_ms": q(0.999),
            "total_max_ms": self.total_max_s * 1e3,
            "total_late_ticks": float(self.total_late),
            "total_ticks": float(total),
            "step_p99_ms": work[min(n - 1, int(0.99 * n))] * 1e3,
        }
        self.n = 0
        self.window_started = now
        return self.summary


