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

__all__ = ["Channel", "LossProcess"]


class LossProcess:
    """Bernoulli or Gilbert–Elliott packet loss: one draw per packet (:meth:`lost`).

    Shared by the simulator's channel and the site bridge's link emulation, so both lose
    packets by the same law.
    """

    def __init__(self, loss: float, loss_model: str, mean_burst_packets: float,
                 rng: random.Random) -> None:
        self.loss = loss
        self.gilbert = loss_model == "gilbert"
        self.rng = rng
        r = 1.0 / mean_burst_packets
        self.p_enter_bad = loss * r / (1.0 - loss) if loss > 0.0 else 0.0
        self.p_leave_bad = r
        self.bad = False

    def lost(self) -> bool:
        """Draw one packet's fate: True if it is lost (Bernoulli or Gilbert–Elliott)."""
        if self.loss <= 0.0:
            return False
        if not self.gilbert:
            return self.rng.random() < self.loss
        # Gilbert–Elliott: update the state, lose everything in the bad state.
        if self.bad:
            self.bad = self.rng.random() >= self.p_leave_bad
        else:
            self.bad = self.rng.random() < self.p_enter_bad
        return self.bad


class Channel:
    """Seeded, deterministic impairments of one link direction."""

    def __init__(self, config: ChannelConfig, control_period_s: float, rng: random.Random) -> None:
        self.config = config
        self.dt = control_period_s
        self.rng = rng
        self.base_ticks = round(config.one_way_delay_s / control_period_s)
        self._loss = LossProcess(config.loss, config.loss_model, config.mean_burst_packets, rng)
        self.sent = self.dropped = self.duplicated = 0

    def _delay_ticks(self) -> int:
        if self.config.jitter_s <= 0.0:
            return max(1, self.base_ticks)
        d = self.config.one_way_delay_s + self.rng.gauss(0.0, self.config.jitter_s)
        return max(1, math.ceil(d / self.dt - 1e-9))

    def transmit(self, send_tick: int) -> list[int]:
        """Arrival ticks of one packet sent at ``send_tick``: none, one, or two."""
        self.sent += 1
        if self._loss.lost():
            self.dropped += 1
            return []
        arrival = send_tick + self._delay_ticks()
        if self.config.duplicate > 0.0 and self.rng.random() < self.config.duplicate:
            self.duplicated += 1
            return [arrival, arrival + 1]
        return [arrival]
