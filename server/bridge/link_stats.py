"""Per-link measurements from the bridge's frame headers (thesis 9.2: time-stamped packets,
delay estimation), pure: every time is passed in, so the numbers can be checked by hand.

RTT by timestamp echo (smoothed like TCP's SRTT, RFC 6298), its median, minimum and low
percentile over recent samples; the one-way delay estimate RTT/2 through a slower EWMA;
RFC 3550 interarrival jitter and cumulative loss; reordering, duplicates and the receive
rate. Sequence numbers are the bridge's per-connection counters, so a new connection
starts a new :class:`LinkStats`. Formulas: ``docs/bridge.md`` (link measurements).
"""

from __future__ import annotations

import math
from collections import deque

from ..sorted_window import SortedWindow

__all__ = ["LinkStats", "MAX_FRAME_RATE_HZ", "SEQ_SLACK", "JITTER_GAIN", "SRTT_GAIN", "DELAY_GAIN", "MAX_SANE_RTT_S",
           "RTT_MEDIAN_SAMPLES", "RTT_HISTORY_SAMPLES"]

JITTER_GAIN = 1.0 / 16.0     # RFC 3550 §6.4.1
SRTT_GAIN = 1.0 / 8.0        # RFC 6298 §2
DELAY_GAIN = 1.0 / 32.0      # slower: the prediction horizon follows this
MAX_SANE_RTT_S = 10.0        # an echo further back than this is corrupt or from another life
RTT_MEDIAN_SAMPLES = 125     # about a second of packets at 125 Hz
RTT_HISTORY_SAMPLES = 2500   # about 20 s at 125 Hz, for percentiles on demand
_DUPLICATE_MEMORY = 1024     # sequence numbers remembered to tell duplicates from reordering
MAX_FRAME_RATE_HZ = 20000.0  # no link sends faster: a jump beyond it is not a loss burst
SEQ_SLACK = 1024             # ... plus this many, and as far behind as duplicates are known


class LinkStats:
    """Receive-side statistics of one link direction, plus the RTT seen through it."""

    __slots__ = (
        "window_s", "received", "duplicates", "reordered", "first_seq", "highest_seq",
        "jitter_s", "_last_arrival_s", "_last_send_s", "_arrivals", "_recent", "_recent_set",
        "rtt_samples", "rtt_last_s", "rtt_min_s", "srtt_s", "one_way_delay_s",
        "rejected_rtt", "last_arrival_s", "_rtts", "_history",
    )

    def __init__(self, *, window_s: float = 1.0) -> None:
        if not window_s > 0.0:
            raise ValueError(f"window_s must be > 0, got {window_s!r}")
        self.window_s = window_s
        self.received = self.duplicates = self.reordered = 0
        self.first_seq: int | None = None
        self.highest_seq: int | None = None
        self.jitter_s = 0.0
        self._last_arrival_s: float | None = None
        self._last_send_s = 0.0
        self._arrivals: deque[float] = deque()
        self._recent: deque[int] = deque()
        self._recent_set: set[int] = set()
        self.rtt_samples = 0
        self.rtt_last_s = math.nan
        self.rtt_min_s = math.inf
        self.srtt_s = math.nan
        self.one_way_delay_s = math.nan
        self.rejected_rtt = 0
        self.last_arrival_s = math.nan
        # kept sorted as samples arrive: the reads (every request, every horizon step)
        # are an index, not a sort of up to 2500 samples
        self._rtts = SortedWindow(RTT_MEDIAN_SAMPLES)
        self._history = SortedWindow(RTT_HISTORY_SAMPLES)

    # ------------------------------------------------------------------ arrivals
    def plausible(self, seq: int, arrival_s: float) -> bool:
        """Whether ``seq`` could follow what arrived: at most :data:`SEQ_SLACK` behind the
        highest, and ahead by no more than the frames a link could have sent since the
        last new one (:data:`MAX_FRAME_RATE_HZ`) plus the slack. One forged number far
        ahead would otherwise count every number skipped as lost, for the rest of the
        connection (the loss is the RFC 3550 expected-minus-received)."""
        high = self.highest_seq
        if high is None or self._last_arrival_s is None:
            return True
        ahead_max = SEQ_SLACK + max(0.0, arrival_s - self._last_arrival_s) * MAX_FRAME_RATE_HZ
        return high - SEQ_SLACK <= seq <= high + ahead_max

    def on_frame(self, seq: int, send_time_s: float, arrival_s: float) -> str:
        """Account one arrival; returns ``"new"``, ``"reordered"``, ``"duplicate"`` or
        ``"implausible"`` (a number no honest sender gives: not counted, see
        :meth:`plausible`; the bridge refuses its frame as ``peer:seq``)."""
        if not self.plausible(seq, arrival_s):
            return "implausible"
        self.last_arrival_s = arrival_s
        self._arrivals.append(arrival_s)
        self._trim(arrival_s)
        if seq in self._recent_set:
            self.duplicates += 1
            return "duplicate"
        self._remember(seq)
        self.received += 1
        if self._last_arrival_s is not None:
            d = (arrival_s - self._last_arrival_s) - (send_time_s - self._last_send_s)
            self.jitter_s += (abs(d) - self.jitter_s) * JITTER_GAIN
        self._last_arrival_s, self._last_send_s = arrival_s, send_time_s
        if self.first_seq is None or self.highest_seq is None:
            self.first_seq = self.highest_seq = seq
            return "new"
        if seq < self.first_seq:
            self.first_seq = seq   # a frame older than the first one we saw: not a loss
        if seq < self.highest_seq:
            self.reordered += 1
            return "reordered"
        self.highest_seq = seq
        return "new"

    def _remember(self, seq: int) -> None:
        self._recent.append(seq)
        self._recent_set.add(seq)
        if len(self._recent) > _DUPLICATE_MEMORY:
            self._recent_set.discard(self._recent.popleft())

    def _trim(self, now_s: float) -> None:
        horizon = now_s - self.window_s
        arrivals = self._arrivals
        while arrivals and arrivals[0] <= horizon:
            arrivals.popleft()

    # ------------------------------------------------------------------ round trips
    def on_rtt(self, rtt_s: float) -> bool:
        """Offer one RTT sample; insane ones (negative, non-finite, huge) are dropped."""
        if not (math.isfinite(rtt_s) and 0.0 <= rtt_s <= MAX_SANE_RTT_S):
            self.rejected_rtt += 1
            return False
        self.rtt_samples += 1
        self.rtt_last_s = rtt_s
        self.rtt_min_s = min(self.rtt_min_s, rtt_s)
        self._rtts.append(rtt_s)
        self._history.append(rtt_s)
        if self.rtt_samples == 1:
            self.srtt_s = rtt_s
            self.one_way_delay_s = rtt_s / 2.0
        else:
            self.srtt_s += (rtt_s - self.srtt_s) * SRTT_GAIN
            self.one_way_delay_s += (rtt_s / 2.0 - self.one_way_delay_s) * DELAY_GAIN
        return True

    # ------------------------------------------------------------------ reads
    @property
    def rtt_median_s(self) -> float:
        """Median of the recent RTT samples (NaN before the first)."""
        return self._rtts.median()

    @property
    def rtt_low_s(self) -> float:
        """10th percentile of the recent RTT samples (nearest rank; NaN before the first).

        Scheduling stalls and queueing on either end only ever make samples *late*, so a
        low percentile stays at the link's base delay through a stall's burst of inflated
        samples that drags the median and the mean up; with jitter σ it sits about 1.3σ
        under the mean RTT. It is what the prediction horizon follows (bridge.py)."""
        return self._rtts.nearest_rank(10.0) if self._rtts else math.nan

    def rtt_percentiles_s(self, qs: tuple[float, ...] = (50.0, 99.0)) -> dict[str, float]:
        """Nearest-rank percentiles of the last :data:`RTT_HISTORY_SAMPLES` RTT samples
        (``{"p50": …, "p99": …, "max": …, "n": …}``; empty before the first)."""
        window = self._history
        if not window:
            return {}
        out: dict[str, float] = {f"p{q:g}": window.nearest_rank(q) for q in qs}
        out["max"], out["n"] = window[-1], len(window)
        return out

    @property
    def expected(self) -> int:
        """Frames expected from the sequence numbers seen (RFC 3550)."""
        if self.first_seq is None or self.highest_seq is None:
            return 0
        return self.highest_seq - self.first_seq + 1

    @property
    def lost(self) -> int:
        """Frames expected but not received (never negative)."""
        return max(0, self.expected - self.received)

    @property
    def loss(self) -> float:
        """Fraction of the expected frames that never arrived (0 before any arrival)."""
        expected = self.expected
        return self.lost / expected if expected else 0.0

    def rx_hz(self, now_s: float) -> float:
        """Frames received per second over the last ``window_s`` (duplicates included)."""
        self._trim(now_s)
        return len(self._arrivals) / self.window_s

    def summary(self, now_s: float) -> dict[str, float | int | None]:
        """SI values, ``None`` for what has not been measured yet."""

        def known(x: float) -> float | None:
            return x if math.isfinite(x) else None

        return {
            "rtt_s": known(self.srtt_s), "rtt_last_s": known(self.rtt_last_s),
            "rtt_min_s": known(self.rtt_min_s), "rtt_median_s": known(self.rtt_median_s),
            "rtt_low_s": known(self.rtt_low_s),
            "one_way_delay_s": known(self.one_way_delay_s),
            "jitter_s": self.jitter_s if self.received > 1 else None,
            "loss": self.loss, "lost": self.lost, "received": self.received,
            "duplicates": self.duplicates, "reordered": self.reordered,
            "rx_hz": self.rx_hz(now_s), "rtt_samples": self.rtt_samples,
        }
