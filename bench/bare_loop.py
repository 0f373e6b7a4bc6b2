"""The bare reference loop: the site loop's own sleep-and-spin scheduler, doing no work.

On a shared machine a loop's lateness is mostly what the other tasks do to it, so the
honest figure for the site loop is its lateness *relative to* a loop that does nothing
but wait for its deadlines the same way, measured in the same run under the same load.
This runs the loop's own scheduler (:class:`cohaptic.site.loop.clock.Deadlines`: the same
deadlines in a phase slot of its own, adaptive spin and resync; the same
:class:`~cohaptic.site.loop.clock.LatenessStats`; the loop process's set-up,
:func:`~cohaptic.site.scheduling.prioritise_loop`: timer slack, nice and slice, SCHED_FIFO
when asked, gc frozen) exactly as
:meth:`cohaptic.site.loop.haptic_loop.HapticLoop.run` does, with the drain, the tick and the snapshot
publish left out. :class:`BareEventLoop` is
the same for the sites' event loops: the site's lag probe on an asyncio loop with nothing
else to do, the reference for the main processes' event-loop lag.
"""

from __future__ import annotations

import gc
import multiprocessing
import statistics
import time
from typing import Any

__all__ = ["BareLoop", "BareEventLoop", "bare_summary", "BARE_SLOT"]

BARE_SLOT = 4          # the phase slot after the three sites' (cohaptic.site.loop.clock.loop_phase_s)


def _bare_main(seconds: float, dt: float, spin_s: float, realtime: bool, out: Any) -> None:
    """The loop process's set-up and :meth:`HapticLoop.run`'s schedule, with no work."""
    from cohaptic.site import scheduling
    from cohaptic.site.loop import clock as loop_clock

    scheduling.set_parent_death_signal()
    granted = scheduling.prioritise_loop(realtime, lambda text: None)
    gc.collect()
    gc.freeze()
    gc.disable()
    clock = time.perf_counter
    deadlines = loop_clock.Deadlines(dt, spin_s, clock, phase_s=loop_clock.loop_phase_s(BARE_SLOT, dt))
    stats = loop_clock.LatenessStats()
    stats.window_started = deadlines.t0
    windows: list[dict[str, float]] = []
    end = clock() + seconds
    t0, cpu0 = time.monotonic(), time.process_time()
    while clock() < end:
        woke, late = deadlines.wait()
        work = clock() - woke                      # nothing: the tick's place
        if stats.add(late, work):
            windows.append(dict(stats.summarise(clock())))
            gc.collect(0)
    wall = time.monotonic() - t0
    out.put({"windows": windows, "total": stats.summary, "realtime": granted,
             "resyncs": deadlines.resyncs, "wall_s": wall,
             "cpu_percent_of_a_core": 100.0 * (time.process_time() - cpu0) / wall})


def bare_summary(raw: dict[str, Any]) -> dict[str, Any]:
    """The bare loop's figures in the shape the benches print (ms; windows skip the
    first, the warm-up)."""
    windows = raw["windows"][1:] or raw["windows"]
    total = raw["total"] or {}

    def med(key: str) -> float | None:
        vals = [w[key] for w in windows if key in w]
        return statistics.median(vals) if vals else None

    ticks = total.get("total_ticks", 0.0)
    return {
        "windows": len(windows), "realtime": raw["realtime"], "wall_s": raw["wall_s"],
        "resyncs": raw.get("resyncs", 0),
        "cpu_percent_of_a_core": raw.get("cpu_percent_of_a_core"),
        "lateness_window_median_ms": {q: med(f"lateness_{q}_ms") for q in ("p50", "p99", "p999")},
        "lateness_window_worst_ms": {q: max((w[f"lateness_{q}_ms"] for w in windows), default=None)
                                     for q in ("p50", "p99", "p999", "max")},
        "lateness_total_ms": {"p50": total.get("total_p50_ms"), "p99": total.get("total_p99_ms"),
                              "p999": total.get("total_p999_ms"), "max": total.get("total_max_ms")},
        "share_late_over_1ms": (total.get("total_late_ticks", 0.0) / ticks) if ticks else None,
        "rate_hz": statistics.median(w["rate_hz"] for w in windows) if windows else None,
    }


class BareLoop:
    """The bare loop in a spawned process for ``seconds``: ``start()``, then ``result()``."""

    def __init__(self, seconds: float, *, dt: float = 0.001, spin_s: float | None = None,
                 realtime: bool = False) -> None:
        from cohaptic.site.loop.clock import DEFAULT_SPIN_S

        self.seconds = seconds
        self.args = (seconds, dt, DEFAULT_SPIN_S if spin_s is None else spin_s, realtime)
        ctx = multiprocessing.get_context("spawn")
        self._queue = ctx.Queue()
        self._proc = ctx.Process(target=_bare_main, args=(*self.args, self._queue),
                                 name="cohaptic-bare-loop", daemon=True)

    def start(self) -> "BareLoop":
        self._proc.start()
        return self

    def result(self, timeout_s: float = 60.0) -> dict[str, Any]:
        try:
            raw = self._queue.get(timeout=self.seconds + timeout_s)
        finally:
            self._proc.join(5.0)
            if self._proc.is_alive():
                self._proc.kill()
        return bare_summary(raw)


def _bare_event_loop_main(seconds: float, realtime: bool, out: Any) -> None:
    import asyncio
    import os

    from cohaptic.site.api.lag_probe import LagProbe

    if realtime:                     # as a --realtime-bridge site's main process
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        except OSError:
            pass

    async def go() -> dict[str, Any]:
        probe = LagProbe()
        probe.start()
        await asyncio.sleep(seconds)
        probe.stop()
        return probe.summary()

    out.put(asyncio.run(go()))


class BareEventLoop:
    """The lag probe on an idle asyncio loop in a spawned process, for ``seconds``."""

    def __init__(self, seconds: float, *, realtime: bool = False) -> None:
        self.seconds = seconds
        ctx = multiprocessing.get_context("spawn")
        self._queue = ctx.Queue()
        self._proc = ctx.Process(target=_bare_event_loop_main,
                                 args=(seconds, realtime, self._queue),
                                 name="cohaptic-bare-event-loop", daemon=True)

    def start(self) -> "BareEventLoop":
        self._proc.start()
        return self

    def result(self, timeout_s: float = 60.0) -> dict[str, Any]:
        try:
            return self._queue.get(timeout=self.seconds + timeout_s)
        finally:
            self._proc.join(5.0)
            if self._proc.is_alive():
                self._proc.kill()
