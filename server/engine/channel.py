"""The channel model of the simulator: one direction of one link (Ch 2, 9.2; Table 2.1).

A packet sent at tick k arrives at tick k + ⌈delay/Tc⌉ with delay = d + jitter, or not
at all. Jitter is a seeded normal of standard deviation ``jitter_s`` around the nominal
one-way delay d (truncated so a packet never arrives before it was sent), so packets
overtake each other (reordering) whenever the jitter is large against the packet period.
Loss is Bernoulli, or Gilbert–Elliott bursts: a two-state Markov chain that loses every
packet in its bad state, with transition probabilities chosen to give the requested
long-run loss and mean burst length (p = loss·r/(1−loss), r = 1/mean_burst). Duplicates
are delivered twice, the copy a tick later.
"""

from __future__ import annotations

import math
import random

from .session import ChannelConfig

__all__ = ["Channel"]


class Channel:
    """Seeded, deterministic impairments of one link direction."""

    def __init__(self, config: ChannelConfig, control_period_s: float, rng: random.Random) -> None:
        self.config = config
        self.dt = control_period_s
        self.rng = rng
        self.base_ticks = round(config.one_way_delay_s / control_period_s)
        self._bad = False
        r = 1.0 / config.mean_burst_packets
        self._p_enter_bad = config.loss * r / (1.0 - config.loss) if config.loss > 0 else 0.0
        self._p_leave_bad = r
        self.sent = self.dropped = self.duplicated = 0

    def _lost(self) -> bool:
        c = self.config
        if c.loss <= 0.0:
            return False
        if c.loss_model == "bernoulli":
            return self.rng.random() < c.loss
        # Gilbert–Elliott: update the state, lose everything in the bad state.
        if self._bad:
            self._bad = self.rng.random() >= self._p_leave_bad
        else:
            self._bad = self.rng.random() < self._p_enter_bad
        return self._bad

    def _delay_ticks(self) -> int:
        if self.config.jitter_s <= 0.0:
            return max(1, self.base_ticks)
        d = self.config.one_way_delay_s + self.rng.gauss(0.0, self.config.jitter_s)
        return max(1, math.ceil(d / self.dt - 1e-9))

    def transmit(self, send_tick: int) -> list[int]:
        """Arrival ticks of one packet sent at ``send_tick``: none, one, or two."""
        self.sent += 1
        if self._lost():
            self.dropped += 1
            return []
        arrival = send_tick + self._delay_ticks()
        if self.config.duplicate > 0.0 and self.rng.random() < self.config.duplicate:
            self.duplicated += 1
            return [arrival, arrival + 1]
        return [arrival]
