"""The haptic loop's clock: absolute deadlines at Tc, the adaptive spin, lateness statistics.

:class:`Deadlines` sleeps until shortly before each deadline ``t0 + k·Tc`` and spins the
rest; the spin adapts to the p95 of the sleep's recent overshoot (at most ``spin_s``), so
a quiet machine does not burn a fifth of a core. A loop that was held up steps its missed
ticks back to back (each counted late) so ``tick × Tc`` keeps to the wall clock its peers
measure delays against; only beyond :data:`RESYNC_S` behind does it re-base.
:class:`LatenessStats` summarises lateness per window and since the start. The OS helpers
(timer slack, parent-death signal, SCHED_FIFO) are Linux-only and fail soft.
"""

from __future__ import annotations

import ctypes
import os
import signal
import time
from typing import Any, Callable

import numpy as np

__all__ = ["Deadlines", "LatenessStats", "RESYNC_S", "DEFAULT_SPIN_S", "WINDOW_TICKS", "LATE_S",
           "set_parent_death_signal", "set_timer_slack_ns", "request_fifo", "normal_scheduling"]

RESYNC_S = 1.0              # further behind than this: re-base the deadlines
DEFAULT_SPIN_S = 0.0002     # busy-wait at most the last 200 µs before a deadline
WINDOW_TICKS = 1000
LATE_S = 0.001              # a tick this late counts as late
_HIST_BIN_S = 1e-5          # since-start lateness histogram: 10 µs bins ...
_HIST_BINS = 5000           # ... up to 50 ms (then one overflow bin)
_SPIN_STEP_S = 2e-6         # adaptive spin: quantile estimator step ...
_SPIN_MIN_S = 2e-5          # ... floor ...
_SPIN_MARGIN_S = 1e-5       # ... and margin over the p95 sleep overshoot


class Deadlines:
    """Absolute deadlines every ``dt`` s: :meth:`wait` returns at the next one."""

    def __init__(self, dt: float, spin_max_s: float,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.dt = dt
        self.spin_max_s = spin_max_s
        self.spin_s = self._q95 = spin_max_s
        self.clock = clock
        self.t0 = clock() + dt
        self.k = 0                  # index of the next deadline
        self.resyncs = 0

    def wait(self) -> tuple[float, float]:
        """Sleep, then spin, until deadline ``k``; ``(woke, lateness_s)``. A wake-up more
        than :data:`RESYNC_S` late re-bases the deadlines (counted in ``resyncs``)."""
        clock = self.clock
        deadline = self.t0 + self.k * self.dt
        wait = deadline - clock()
        spin = self.spin_s
        if wait > spin:
            time.sleep(wait - spin)
            # running p95 of the sleep's overshoot (a stochastic quantile estimate): spin
            # just that long, so a quiet machine spins little and a busy one up to spin_s
            over = clock() - (deadline - spin)
            q95 = self._q95 + _SPIN_STEP_S * (0.95 if over > self._q95 else -0.05)
            self._q95 = min(self.spin_max_s, max(_SPIN_MIN_S, q95))
            self.spin_s = min(self.spin_max_s, self._q95 + _SPIN_MARGIN_S)
        while clock() < deadline:
            pass
        woke = clock()
        late = woke - deadline
        if late > RESYNC_S:
            self.resyncs += 1
            self.t0 = woke - self.k * self.dt
        self.k += 1
        return woke, late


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


# ---------------------------------------------------------------- OS helpers
def _libc() -> Any:
    try:
        return ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None


def set_parent_death_signal() -> None:
    """Linux: SIGTERM this process when its parent dies, so no loop is orphaned."""
    libc = _libc()
    if libc is not None:
        try:
            libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)      # PR_SET_PDEATHSIG
        except Exception:
            pass


def set_timer_slack_ns(ns: int) -> None:
    """Linux: shrink the timer slack (default 50 µs) so sleeps end closer to the deadline."""
    libc = _libc()
    if libc is not None:
        try:
            libc.prctl(29, ns, 0, 0, 0)                       # PR_SET_TIMERSLACK
        except Exception:
            pass


def request_fifo(log: Callable[[str], None]) -> bool:
    """``--realtime``: SCHED_FIFO at priority 50 if permitted; say clearly when not."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
    except (PermissionError, OSError, AttributeError) as exc:
        log(f"realtime: SCHED_FIFO refused ({exc}); running with the normal scheduler "
            "(grant CAP_SYS_NICE or an rtprio limit to enable it)")
        return False
    log("realtime: running under SCHED_FIFO priority 50")
    return True


def normal_scheduling() -> None:
    """In a child of a site whose main process runs under SCHED_FIFO (``--realtime-bridge``):
    back to the normal policy, so the viewer or the analysis worker never outranks other
    work (a spawned child inherits its parent's policy). A no-op when already normal."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (PermissionError, OSError, AttributeError):
        pass
