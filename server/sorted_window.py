"""The last N samples of a measurement, kept sorted as they arrive.

The read endpoints report percentiles of recent windows (a link's RTTs, the event loop's
lag). Sorting a 2000-sample window on every request cost tens of µs of the main
process's event loop per window per request; keeping it sorted costs one ``insort`` and
one deletion per sample (a memmove of at most N pointers), at the sample's own rate,
and a read is an index.
"""

from __future__ import annotations

import math
from bisect import bisect_left, insort
from collections import deque
from typing import Iterator

__all__ = ["SortedWindow"]


class SortedWindow:
    """The last ``capacity`` samples (finite numbers), in arrival order and sorted.

    ``window[i]`` is the i-th smallest sample; ``len(window)`` how many are held (at
    most ``capacity``: a new sample evicts the oldest).
    """

    __slots__ = ("capacity", "_arrivals", "_sorted")

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity!r}")
        self.capacity = capacity
        self._arrivals: deque[float] = deque()
        self._sorted: list[float] = []

    def append(self, x: float) -> None:
        """Add one sample; beyond ``capacity``, the oldest one leaves."""
        if len(self._arrivals) == self.capacity:
            oldest = self._arrivals.popleft()
            del self._sorted[bisect_left(self._sorted, oldest)]
        self._arrivals.append(x)
        insort(self._sorted, x)

    def __len__(self) -> int:
        return len(self._sorted)

    def __bool__(self) -> bool:
        return bool(self._sorted)

    def __getitem__(self, i: int) -> float:
        return self._sorted[i]

    def __iter__(self) -> Iterator[float]:
        """The samples, smallest first."""
        return iter(self._sorted)

    def nearest_rank(self, p: float) -> float:
        """The nearest-rank ``p``-th percentile (``p`` in percent, 0–100): the smallest
        sample with at least p % of the window at or below it. IndexError when empty."""
        n = len(self._sorted)
        if not n:
            raise IndexError("nearest_rank of an empty window")
        return self._sorted[min(n - 1, max(0, math.ceil(p / 100.0 * n) - 1))]

    def median(self) -> float:
        """The median (the mean of the middle two for an even count); NaN when empty."""
        s, n = self._sorted, len(self._sorted)
        if not n:
            return math.nan
        mid = n // 2
        return s[mid] if n % 2 else 0.5 * (s[mid - 1] + s[mid])

    def ordered(self) -> list[float]:
        """A copy of the samples, smallest first."""
        return list(self._sorted)
