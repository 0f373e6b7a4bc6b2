"""Event-loop lag probe: how late a timer due every few milliseconds actually fires.

The site's main process carries the peer bridge on one asyncio loop; anything that holds
that loop (or the GIL under it) delays every peer frame by as long. A timer on absolute
deadlines measures it directly: its lateness is the loop's stall, whatever caused it
(a long callback, an import holding the GIL, a process starved of CPU). To tell those
apart, each lag is also charged with the CPU this process used meanwhile (all threads):
a lag the process spent working (``busy``) is its own, one it spent waiting for a core
is the machine's. The summary is in ``GET /api/metrics`` (``event_loop``): the recent
window and the maximum since the probe started, which is the start of the site.
"""

from __future__ import annotations

import asyncio
import gc
import os
import time
from typing import Any

from ...sorted_window import SortedWindow

__all__ = ["LagProbe", "PROBE_INTERVAL_S", "STALL_S"]

PROBE_INTERVAL_S = 0.005      # one timer every 5 ms (epoll rounds timeouts up to 1 ms)
WINDOW_SAMPLES = 2000         # the recent window: the last 10 s
STALL_S = 0.020               # a lag beyond this counts as a stall


def _fifo() -> bool:
    """Whether this thread (the event loop's: the read routes run on it) runs under
    SCHED_FIFO."""
    try:
        policy = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
        return policy == os.SCHED_FIFO
    except (OSError, AttributeError):
        return False


class LagProbe:
    """A self-rescheduling ``call_at`` timer on the running loop, recording its lateness."""

    def __init__(self, interval_s: float = PROBE_INTERVAL_S) -> None:
        if not 0.0005 <= interval_s <= 1.0:
            raise ValueError(f"interval_s must be in [0.5 ms, 1 s], got {interval_s!r}")
        self.interval_s = interval_s
        self.window = SortedWindow(WINDOW_SAMPLES)    # sorted as it fills: no sort per summary
        self.samples = 0
        self.max_s = 0.0
        self.max_at_s: float | None = None      # seconds after start of the worst lag
        self.stalls = 0
        self.busy_max_s = 0.0                   # the worst lag this process's own work explains
        self.busy_max_at_s: float | None = None
        self.busy_stalls = 0
        self._cpu = 0.0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._handle: asyncio.TimerHandle | None = None
        self._due = 0.0
        self._t0 = 0.0
        self.gc_max_s = 0.0                     # the longest garbage collection seen ...
        self.gc_max_generation = -1             # ... and its generation
        self.gc_slow = 0                        # collections longer than STALL_S
        self._gc_t = 0.0

    def start(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        """Start on ``loop`` (default: the running loop); idempotent."""
        if self._handle is not None:
            return
        self._loop = loop or asyncio.get_running_loop()
        gc.callbacks.append(self._on_gc)
        self._t0 = self._loop.time()
        self._cpu = time.process_time()
        self._due = self._t0 + self.interval_s
        self._handle = self._loop.call_at(self._due, self._fire)

    def stop(self) -> None:
        if self._handle is not None:
            self._handle.cancel()
            self._handle = None
        if self._on_gc in gc.callbacks:
            gc.callbacks.remove(self._on_gc)

    def _on_gc(self, phase: str, info: dict[str, Any]) -> None:
        """Time every collection: a full one over a big heap is a stall of its own."""
        if phase == "start":
            self._gc_t = time.perf_counter()
            return
        took = time.perf_counter() - self._gc_t
        if took > self.gc_max_s:
            self.gc_max_s, self.gc_max_generation = took, int(info.get("generation", -1))
        if took > STALL_S:
            self.gc_slow += 1

    def _fire(self) -> None:
        loop = self._loop
        assert loop is not None
        now = loop.time()
        cpu = time.process_time()
        self.record(now - self._due, now - self._t0, cpu - self._cpu)
        self._cpu = cpu
        self._due += self.interval_s
        if self._due <= now:                 # missed whole periods: start again from now
            self._due = now + self.interval_s
        self._handle = loop.call_at(self._due, self._fire)

    def record(self, lag_s: float, at_s: float, cpu_s: float = 0.0) -> None:
        """One lateness sample (``at_s`` after the start), with the CPU seconds this
        process used since the previous one: ``min(lag, cpu)`` of it was its own work."""
        lag_s = max(0.0, lag_s)
        busy = min(lag_s, max(0.0, cpu_s))
        if busy > self.busy_max_s:
            self.busy_max_s, self.busy_max_at_s = busy, at_s
        if busy > STALL_S:
            self.busy_stalls += 1
        self.window.append(lag_s)
        self.samples += 1
        if lag_s > self.max_s:
            self.max_s, self.max_at_s = lag_s, at_s
        if lag_s > STALL_S:
            self.stalls += 1

    def summary(self) -> dict[str, Any]:
        """Lag p50/p99/max of the recent window, and the worst since the start (ms)."""
        w = self.window
        n = len(w)

        def q(p: float) -> float | None:
            return w[min(n - 1, int(p * n))] * 1e3 if n else None

        return {"interval_ms": self.interval_s * 1e3, "samples": self.samples,
                "window_samples": n, "lag_p50_ms": q(0.5), "lag_p99_ms": q(0.99),
                "lag_max_ms": w[-1] * 1e3 if n else None,
                "max_since_start_ms": self.max_s * 1e3,
                "max_at_s": self.max_at_s, "stalls_over_20ms": self.stalls,
                "busy_max_ms": self.busy_max_s * 1e3, "busy_max_at_s": self.busy_max_at_s,
                "busy_stalls_over_20ms": self.busy_stalls,
                "sched_fifo": _fifo(),
                "gc_max_ms": self.gc_max_s * 1e3, "gc_max_generation": self.gc_max_generation,
                "gc_over_20ms": self.gc_slow,
                "running_s": (self._loop.time() - self._t0) if self._loop else 0.0,
                "now_monotonic_s": time.monotonic()}
