"""A probe's records → round trip, jitter, loss and reordering (thesis Table 2.1).

Each probe packet has a sequence number, a send time and, if it came back, a receive
time. Jitter is the RFC 3550 interarrival jitter (section 6.4.1, A.8): the running
estimate ``J += (|D(i-1, i)| - J) / 16``, where ``D`` is the difference of two
packets' transit times in order of arrival, taken here on the round trip so that the
two clocks are one. A packet is reordered when it arrives after one with a higher sequence.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Iterable, Sequence

__all__ = ["ProbeRecord", "PathStats", "path_stats", "rfc3550_jitter_s"]


@dataclass(frozen=True)
class ProbeRecord:
    """One echoed probe packet: its sequence, when it left and when it came back (s)."""

    seq: int
    sent_s: float
    received_s: float


@dataclass(frozen=True)
class PathStats:
    """What a path did to ``sent`` probe packets (times in seconds)."""

    sent: int
    received: int
    rtt_mean_s: float
    rtt_min_s: float
    rtt_max_s: float
    rtt_median_s: float
    jitter_s: float
    loss: float
    reordered: int
    duplicates: int

    def as_dict(self) -> dict[str, float | int]:
        """Plain numbers for JSON/TOML."""
        return asdict(self)


def rfc3550_jitter_s(transits_s: Sequence[float]) -> float:
    """RFC 3550's interarrival jitter of transit times in arrival order (gain 1/16)."""
    jitter = 0.0
    for previous, current in zip(transits_s, transits_s[1:]):
        jitter += (abs(current - previous) - jitter) / 16.0
    return jitter


def path_stats(sent: int, records: Iterable[ProbeRecord]) -> PathStats:
    """The statistics of ``sent`` probes of which ``records`` came back, in arrival
    order (a duplicate echo is counted once, and apart)."""
    if sent < 0:
        raise ValueError(f"sent must be >= 0, got {sent}")
    seen: set[int] = set()
    arrivals: list[ProbeRecord] = []
    duplicates = 0
    for r in records:
        if r.seq in seen:
            duplicates += 1
            continue
        seen.add(r.seq)
        arrivals.append(r)
    reordered, highest = 0, -1
    for r in arrivals:
        if r.seq < highest:
            reordered += 1
        highest = max(highest, r.seq)
    rtts = [r.received_s - r.sent_s for r in arrivals]
    received = len(rtts)
    loss = 0.0 if sent == 0 else max(0.0, 1.0 - received / sent)
    if not rtts:
        nan = math.nan
        return PathStats(sent, 0, nan, nan, nan, nan, nan, loss, 0, duplicates)
    ordered = sorted(rtts)
    mid = received // 2
    median = ordered[mid] if received % 2 else 0.5 * (ordered[mid - 1] + ordered[mid])
    return PathStats(sent, received, sum(rtts) / received, ordered[0], ordered[-1], median,
                     rfc3550_jitter_s(rtts), loss, reordered, duplicates)
