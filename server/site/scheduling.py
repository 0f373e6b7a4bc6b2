"""The OS scheduling of a site's processes: SCHED_FIFO, nice, the fair scheduler's slice.

Linux-only helpers that fail soft (a container without CAP_SYS_NICE still runs): the
priority ladder puts the haptic loop first, then the main process (bridge, API), then the
viewer, so the 1 kHz loop keeps its deadlines on a shared machine (docs/site.md).
"""

from __future__ import annotations

import ctypes
import os
import platform
import signal
import struct
from typing import Any, Callable

__all__ = ["LOOP_NICE", "MAIN_NICE", "LOOP_SLICE_S", "set_parent_death_signal",
           "set_timer_slack_ns", "request_fifo", "normal_scheduling", "set_nice",
           "set_thread_nice", "set_fair_slice", "prioritise_loop"]

LOOP_NICE = -10              # the priority ladder under the fair scheduler: loop first, ...
MAIN_NICE = -5               # ... then the main process (bridge, API), then the viewer (+5)
LOOP_SLICE_S = 1e-4          # the loop's requested EEVDF slice: a short one is picked sooner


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


def normal_scheduling(nice: int = 0) -> None:
    """In a child of a site's main process (the viewer, the analysis worker): back to the
    normal policy at ``nice`` (at least 0), so it never outranks the loop or the bridge.
    A spawned child inherits its parent's policy (SCHED_FIFO with ``--realtime-bridge``)
    and nice (:data:`MAIN_NICE`)."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (PermissionError, OSError, AttributeError):
        pass
    set_nice(max(0, nice))


def set_nice(nice: int) -> bool:
    """This process's nice value, in every thread it has now (on Linux nice is per
    thread: numpy's BLAS threads, say, start at import, before a loop process can set
    its own) and so in those it starts after. False when refused: a negative value needs
    CAP_SYS_NICE or an RLIMIT_NICE that allows it."""
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    if not all(set_thread_nice(tid, nice) for tid in tids):
        return False
    return os.getpriority(os.PRIO_PROCESS, 0) == nice


def set_thread_nice(tid: int, nice: int) -> bool:
    """One thread's nice value, such as a just-spawned child's main thread (its pid): a
    parent lowers a child at once, before the child's imports run at the parent's rung.
    False when refused; a thread already gone counts as done."""
    try:
        os.setpriority(os.PRIO_PROCESS, tid, nice)
    except ProcessLookupError:
        return True
    except OSError:
        return False
    return True


_SCHED_SETATTR = {"x86_64": 314, "aarch64": 274}
_SCHED_ATTR = struct.Struct("<IIQiIQQQII")          # struct sched_attr, SCHED_ATTR_SIZE_VER1


def set_fair_slice(slice_s: float) -> bool:
    """Linux 6.12+: ask the EEVDF fair scheduler for a short slice for this thread
    (``sched_attr.sched_runtime`` under SCHED_OTHER), so a waking loop is picked ahead of
    the long-running tasks of its nice level (its virtual deadline is near). The nice
    value is passed through unchanged. False where the kernel or machine does not have
    it (older kernels refuse or ignore it: read ``se.slice`` in /proc/self/sched)."""
    nr = _SCHED_SETATTR.get(platform.machine())
    libc = _libc()
    if nr is None or libc is None:
        return False
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            return False
        nice = os.getpriority(os.PRIO_PROCESS, 0)
        attr = ctypes.create_string_buffer(_SCHED_ATTR.pack(
            _SCHED_ATTR.size, os.SCHED_OTHER, 0, nice, 0, int(slice_s * 1e9), 0, 0, 0, 1024))
        return libc.syscall(nr, 0, attr, 0) == 0
    except (OSError, AttributeError):
        return False


def prioritise_loop(realtime: bool, log: Callable[[str], None]) -> bool:
    """A loop process's set-up, shared by the site loop and the bench's bare loop: a 1 ns
    timer slack, nice :data:`LOOP_NICE` with a :data:`LOOP_SLICE_S` fair slice (the top
    of the site's priority ladder under the normal scheduler: measured, p99 lateness
    from 4.9-6.3 ms to 0.5-0.9 ms with three sites on two cores, docs/site.md), then
    SCHED_FIFO when ``realtime`` asks for it. Whether FIFO was granted."""
    set_timer_slack_ns(1)
    if not set_nice(LOOP_NICE):
        log(f"loop: nice {LOOP_NICE} refused (needs CAP_SYS_NICE); running at nice "
            f"{os.getpriority(os.PRIO_PROCESS, 0)}")
    set_fair_slice(LOOP_SLICE_S)
    return request_fifo(log) if realtime else False
