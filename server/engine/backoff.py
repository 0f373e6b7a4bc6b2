"""Reconnect backoff: capped exponential delay with multiplicative jitter.

One rule for everything that redials (the peer bridge's dialer, the simulated hand
client): start small, double per failed attempt up to a cap, and jitter each delay so that
processes restarted together do not retry in lockstep. Pure: the caller owns the clock and
the random generator.
"""

from __future__ import annotations

import random

__all__ = ["BACKOFF_INITIAL_S", "BACKOFF_CAP_S", "BACKOFF_JITTER", "backoff_delay_s"]

BACKOFF_INITIAL_S = 0.2
BACKOFF_CAP_S = 5.0
BACKOFF_JITTER = 0.2


def backoff_delay_s(attempt: int, rng: random.Random, *, initial_s: float = BACKOFF_INITIAL_S,
                    cap_s: float = BACKOFF_CAP_S, jitter: float = BACKOFF_JITTER) -> float:
    """The delay before retry number ``attempt`` (0 for the first): ``initial·2^attempt``,
    at most ``cap_s``, times a uniform factor in ``[1 − jitter, 1 + jitter]`` (then capped
    again), so that sites restarted together do not redial in lockstep."""
    base = initial_s * 2.0 ** min(max(attempt, 0), 32)
    return min(cap_s, min(cap_s, base) * rng.uniform(1.0 - jitter, 1.0 + jitter))
