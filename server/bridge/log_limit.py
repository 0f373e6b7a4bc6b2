"""Rate-limited warnings: one line per kind of event per interval, with a count.

A peer retrying in a loop, or an attacker, can trigger thousands of refusals a second.
:class:`RateLimitedLog` writes the first of each kind at once, then at most one line per
``interval_s`` saying how many were held back; the counts stay exact in
``runtime.rejected``.
"""

from __future__ import annotations

import logging
import time
from typing import Any, Callable, Hashable

__all__ = ["RateLimitedLog", "LOG_INTERVAL_S"]

LOG_INTERVAL_S = 10.0
_MAX_KEYS = 256


class RateLimitedLog:
    """Warnings keyed by kind (a reason, a peer and a reason...), at most one per interval."""

    def __init__(self, logger: logging.Logger, interval_s: float = LOG_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.logger = logger
        self.interval_s = interval_s
        self.clock = clock
        self._last: dict[Hashable, list[float]] = {}     # key -> [last written, held back]
        self.written = 0
        self.suppressed = 0

    def warning(self, key: Hashable, fmt: str, *args: Any) -> bool:
        """Log ``fmt % args`` unless a line of this ``key`` was written within the
        interval; True if it was written."""
        return self.log(logging.WARNING, key, fmt, *args)

    def info(self, key: Hashable, fmt: str, *args: Any) -> bool:
        """As :meth:`warning`, at INFO (a link going up or down: a flapping link would
        otherwise write two lines per flap)."""
        return self.log(logging.INFO, key, fmt, *args)

    def log(self, level: int, key: Hashable, fmt: str, *args: Any) -> bool:
        """Log ``fmt % args`` at ``level`` unless a line of this ``key`` was written
        within the interval; True if it was written."""
        now = self.clock()
        state = self._last.get(key)
        if state is not None and now - state[0] < self.interval_s:
            state[1] += 1
            self.suppressed += 1
            return False
        held = int(state[1]) if state is not None else 0
        if held:
            fmt += " (%d more like it in the last %.0f s)"
            args = (*args, held, now - state[0])
        if len(self._last) >= _MAX_KEYS and key not in self._last:
            self._last.clear()                # a flood of distinct keys: start afresh
        self._last[key] = [now, 0]
        self.logger.log(level, fmt, *args)
        self.written += 1
        return True
