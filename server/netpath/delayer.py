"""An NFQUEUE delayer: each queued packet held its one-way delay, then let go, in order.

iptables sends a link direction's packets to a queue (``-j NFQUEUE --queue-num N``);
this program takes each one as it arrives, gives it a due time ``arrival + D + e`` (``e``
normal with standard deviation J, the thesis's delayed channel of Ch 2 with jitter) but
never before the previous packet's of that queue, so nothing is reordered, and accepts it
then. One thread does everything: it waits on the queues' sockets until the earliest due
time (a heap across queues), so a packet's release is late only by the wake-up latency
(SCHED_FIFO where permitted). Loss is the kernel's (``iptables -m statistic``), or here
with ``loss`` (the verdict drop) when the delayer runs alone.
"""

from __future__ import annotations

import heapq
import json
import os
import random
import select
import signal
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

from ..engine.errors import CohapticError

__all__ = ["DelaySpec", "NetpathUnavailable", "Delayer", "load_netfilterqueue", "realtime"]

MAX_DELAY_S = 10.0          # a held packet is a kernel buffer: nothing longer is a path
QUEUE_MAX_LEN = 4096        # packets the kernel keeps queued for us before dropping


class NetpathUnavailable(CohapticError):
    """The kernel-path delay cannot run here (no netfilterqueue, not root, no NFQUEUE)."""


@dataclass(frozen=True)
class DelaySpec:
    """One queue's delay: the queue number, one-way delay and jitter (s), loss (0..1)."""

    queue: int
    delay_s: float
    jitter_s: float = 0.0
    loss: float = 0.0

    def __post_init__(self) -> None:
        if not 0 <= self.queue <= 65535:
            raise CohapticError(f"queue must be 0..65535, got {self.queue}")
        for name in ("delay_s", "jitter_s"):
            v = getattr(self, name)
            if not (0.0 <= v <= MAX_DELAY_S):
                raise CohapticError(f"{name} must be within 0..{MAX_DELAY_S:g} s, got {v!r}")
        if not 0.0 <= self.loss < 1.0:
            raise CohapticError(f"loss must be a probability in [0, 1), got {self.loss!r}")


def load_netfilterqueue() -> Any:
    """The ``netfilterqueue`` module, or one clear line saying how to get it."""
    try:
        import netfilterqueue
    except ImportError:
        raise NetpathUnavailable(
            "the kernel-path delayer needs the netfilterqueue package (Linux; "
            "apt-get install libnetfilter-queue-dev gcc, then pip install 'cohaptic[netpath]')"
        ) from None
    return netfilterqueue


def realtime(priority: int = 60) -> bool:
    """SCHED_FIFO for this process if permitted (the release is then late by microseconds,
    not by a time slice); False, silently, where it is not."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (AttributeError, PermissionError, OSError):
        return False


@dataclass
class _QueueState:
    spec: DelaySpec
    last_due_s: float = 0.0
    received: int = 0
    released: int = 0
    dropped: int = 0


@dataclass
class Delayer:
    """Holds the packets of ``specs``' queues; ``run`` until ``stop`` (or a signal)."""

    specs: Sequence[DelaySpec]
    seed: int | None = None
    clock: Callable[[], float] = time.monotonic
    lateness_s: list[float] = field(default_factory=list)   # release time - due time
    _stop: bool = False

    def __post_init__(self) -> None:
        queues = [s.queue for s in self.specs]
        if not queues:
            raise CohapticError("a delayer needs at least one queue")
        if len(set(queues)) != len(queues):
            raise CohapticError(f"each queue once, got {queues}")
        self._rng = random.Random(self.seed)
        self._state = {s.queue: _QueueState(s) for s in self.specs}
        self._heap: list[tuple[float, int, Any]] = []
        self._seq = 0
        self._cpu_at_ready_s = 0.0
        self._wake_r, self._wake_w = os.pipe()     # stop() wakes the select at once
        os.set_blocking(self._wake_w, False)

    def due_s(self, state: _QueueState, arrival_s: float) -> float:
        """The packet's release time: arrival + delay + jitter, not before its predecessor's."""
        spec = state.spec
        extra = self._rng.gauss(0.0, spec.jitter_s) if spec.jitter_s > 0.0 else 0.0
        due = max(arrival_s + max(0.0, spec.delay_s + extra), state.last_due_s)
        state.last_due_s = due
        return due

    def _on_packet(self, state: _QueueState, packet: Any) -> None:
        now = self.clock()
        state.received += 1
        if state.spec.loss > 0.0 and self._rng.random() < state.spec.loss:
            state.dropped += 1
            packet.drop()
            return
        heapq.heappush(self._heap, (self.due_s(state, now), self._seq, (state, packet)))
        self._seq += 1

    def _release_due(self) -> None:
        now = self.clock()
        while self._heap and self._heap[0][0] <= now:
            due, _, (state, packet) = heapq.heappop(self._heap)
            packet.accept()
            state.released += 1
            if len(self.lateness_s) < 1_000_000:
                self.lateness_s.append(now - due)
            now = self.clock()

    def stop(self, *_: Any) -> None:
        """End ``run`` (safe from a signal handler or another thread)."""
        self._stop = True
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    def run(self, on_ready: Callable[[], None] | None = None) -> None:
        """Bind every queue and hold packets until stopped; on stop, release what is held
        (a stopping delayer must not swallow packets the kernel gave it)."""
        nfq = load_netfilterqueue()
        bound: list[Any] = []
        try:
            for q, state in self._state.items():
                handle = nfq.NetfilterQueue()
                try:
                    handle.bind(q, lambda p, st=state: self._on_packet(st, p),
                                max_len=QUEUE_MAX_LEN, mode=nfq.COPY_META)
                except OSError as exc:
                    raise NetpathUnavailable(
                        f"cannot bind NFQUEUE {q} ({exc}): needs root (CAP_NET_ADMIN), the "
                        f"kernel's nfnetlink_queue, and no other program on that queue") from None
                bound.append(handle)
            fds = {h.get_fd(): h for h in bound}
            self._cpu_at_ready_s = time.process_time()
            if on_ready is not None:
                on_ready()
            while not self._stop:
                timeout = None
                if self._heap:
                    timeout = max(0.0, self._heap[0][0] - self.clock())
                try:
                    ready, _, _ = select.select([*fds, self._wake_r], [], [], timeout)
                except InterruptedError:
                    ready = []
                for fd in ready:
                    if fd in fds:
                        fds[fd].run(block=False)
                self._release_due()
        finally:
            while self._heap:
                _, _, (state, packet) = heapq.heappop(self._heap)
                try:
                    packet.accept()
                    state.released += 1
                except Exception:  # the queue may already be gone
                    pass
            for handle in bound:
                handle.unbind()

    def stats(self) -> dict[str, Any]:
        """Per-queue counts and the release lateness (ms) p50/p99/max."""
        late = sorted(self.lateness_s)

        def pct(q: float) -> float | None:
            return late[min(len(late) - 1, int(q * len(late)))] * 1e3 if late else None

        return {
            "queues": {str(q): {"delay_ms": st.spec.delay_s * 1e3, "jitter_ms": st.spec.jitter_s * 1e3,
                                "received": st.received, "released": st.released,
                                "dropped": st.dropped}
                       for q, st in self._state.items()},
            "lateness_ms": {"p50": pct(0.5), "p99": pct(0.99), "max": late[-1] * 1e3 if late else None,
                            "n": len(late)},
            "cpu_s": time.process_time() - self._cpu_at_ready_s,   # since bound: per packet
        }


def serve(specs: Sequence[DelaySpec], *, seed: int | None = None, use_realtime: bool = True,
          stats_path: str | None = None) -> int:
    """Run a delayer in this process until SIGTERM/SIGINT: prints one ``ready`` line once
    every queue is bound (what ``SiteNet`` waits for), and its stats as JSON at the end."""
    delayer = Delayer(specs, seed=seed)
    signal.signal(signal.SIGTERM, delayer.stop)
    signal.signal(signal.SIGINT, delayer.stop)
    rt = realtime() if use_realtime else False
    desc = ", ".join(f"queue {s.queue}: {s.delay_s * 1e3:g} ms" +
                     (f" ± {s.jitter_s * 1e3:g}" if s.jitter_s else "") +
                     (f", loss {s.loss:g}" if s.loss else "") for s in specs)

    def ready() -> None:
        print(f"cohaptic netpath: ready ({desc}; {'SCHED_FIFO' if rt else 'normal scheduling'})",
              flush=True)

    delayer.run(on_ready=ready)
    doc = json.dumps(delayer.stats())
    if stats_path:
        with open(stats_path, "w") as fh:
            fh.write(doc)
    print(f"cohaptic netpath: stats {doc}", file=sys.stderr, flush=True)
    return 0
