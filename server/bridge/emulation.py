"""In-application link emulation for single-machine runs (``--emulate-links``).

Where the kernel has no ``netem``, each site delays, jitters, drops and duplicates its
*outgoing* frames per link: the simulator's channel model (:mod:`cohaptic.engine.channel`,
Ch 2, 9.2) with continuous delays, from the session's link settings or a named profile of
the thesis's Table 2.1. :class:`LinkEmulator` never blocks: each frame's fate is drawn at
:meth:`~LinkEmulator.submit` and its release scheduled on the event loop's timers, led by
their learnt mean lateness (at most :data:`MAX_TIMER_LEAD_S`) so the mean release time is
the due time. Details and profiles: ``docs/bridge.md`` (link emulation).
"""

from __future__ import annotations

import asyncio
import math
import random
from dataclasses import dataclass
from typing import Callable

from ..engine.channel import LossProcess
from ..engine.session import ChannelConfig, Session

__all__ = [
    "NetworkProfile", "NETWORK_PROFILES", "LinkImpairment", "impairment_for",
    "LinkEmulator", "DUPLICATE_LAG_S", "MAX_TIMER_LEAD_S",
]

DUPLICATE_LAG_S = 1e-3     # a duplicate follows its original one control period later
MAX_TIMER_LEAD_S = 2e-3    # never schedule more than this ahead of the due time
LATENESS_GAIN = 1.0 / 64.0


@dataclass(frozen=True)
class NetworkProfile:
    """One row of Table 2.1 (links from Manchester, Marsh et al.)."""

    name: str
    rtt_s: float
    jitter_rms_s: float
    packet_rate_hz: float    # the thesis's measured rate; informative, not applied


NETWORK_PROFILES: dict[str, NetworkProfile] = {
    p.name: p for p in (
        NetworkProfile("bristol", 0.0143, 0.00034, 69.9),
        NetworkProfile("amsterdam", 0.0276, 0.00454, 36.2),
        NetworkProfile("north-carolina", 0.104, 0.000038, 9.62),
        NetworkProfile("lan", 0.00046, 0.000047, 2170.0),
    )
}


@dataclass(frozen=True)
class LinkImpairment:
    """What one direction of one link does to the frames sent through it."""

    one_way_delay_s: float
    jitter_s: float = 0.0
    loss: float = 0.0
    loss_model: str = "bernoulli"
    mean_burst_packets: float = 3.0
    duplicate: float = 0.0

    def __post_init__(self) -> None:
        for name in ("one_way_delay_s", "jitter_s", "loss", "duplicate"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0.0:
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        if self.loss >= 1.0 or self.duplicate >= 1.0:
            raise ValueError("loss and duplicate must be probabilities < 1")
        if self.loss_model not in ("bernoulli", "gilbert"):
            raise ValueError(f"unknown loss model {self.loss_model!r}")
        if self.mean_burst_packets < 1.0:
            raise ValueError("mean_burst_packets must be >= 1")

    @staticmethod
    def from_channel(channel: ChannelConfig) -> "LinkImpairment":
        """The impairment of a session channel (one direction of a link)."""
        return LinkImpairment(channel.one_way_delay_s, channel.jitter_s, channel.loss,
                              channel.loss_model, channel.mean_burst_packets, channel.duplicate)

    @staticmethod
    def from_profile(profile: NetworkProfile) -> "LinkImpairment":
        """A Table 2.1 profile's impairment: half its RTT, its jitter, no loss."""
        return LinkImpairment(profile.rtt_s / 2.0, profile.jitter_rms_s)


def impairment_for(session: Session, sender: int, receiver: int,
                   profile: str | None = None) -> LinkImpairment:
    """The impairment of the ``sender → receiver`` direction: the named profile's, or the
    session link's own channel settings."""
    if profile is not None:
        try:
            return LinkImpairment.from_profile(NETWORK_PROFILES[profile])
        except KeyError:
            raise ValueError(f"unknown network profile {profile!r}; choose one of "
                             f"{', '.join(NETWORK_PROFILES)}") from None
    return LinkImpairment.from_channel(session.link(sender, receiver).channel_from(sender))


class LinkEmulator:
    """Delays, jitters, drops and duplicates the frames of one outgoing link."""

    def __init__(self, impairment: LinkImpairment, release: Callable[[bytes], None], *,
                 rng: random.Random | None = None,
                 loop: asyncio.AbstractEventLoop | None = None) -> None:
        self.impairment = impairment
        self.release = release
        self.rng = rng or random.Random()
        self._loss = LossProcess(impairment.loss, impairment.loss_model,
                                 impairment.mean_burst_packets, self.rng)
        self._loop = loop
        self._closed = False
        self.in_flight = 0
        self.submitted = self.dropped = self.duplicated = self.released = 0
        self.max_lateness_s = 0.0
        self.sum_lateness_s = 0.0
        self.timer_lateness_s = 0.0      # EWMA of (fire time − scheduled time)

    def plan(self) -> list[float]:
        """The fate of one frame: the delays after which its copies leave (none: lost)."""
        if self._loss.lost():
            return []
        imp = self.impairment
        d = imp.one_way_delay_s
        if imp.jitter_s > 0.0:
            d = max(0.0, d + self.rng.gauss(0.0, imp.jitter_s))
        if imp.duplicate > 0.0 and self.rng.random() < imp.duplicate:
            return [d, d + DUPLICATE_LAG_S]
        return [d]

    def submit(self, frame: bytes) -> None:
        """Schedule ``frame`` for release at its due time(s); returns at once."""
        if self._closed:
            return
        self.submitted += 1
        delays = self.plan()
        if not delays:
            self.dropped += 1
            return
        if len(delays) > 1:
            self.duplicated += 1
        loop = self._loop or asyncio.get_running_loop()
        now = loop.time()
        lead = min(MAX_TIMER_LEAD_S, max(0.0, self.timer_lateness_s))
        for d in delays:
            self.in_flight += 1
            at = max(now, now + d - lead)
            loop.call_at(at, self._fire, frame, now + d, at, loop)

    def _fire(self, frame: bytes, due: float, scheduled: float,
              loop: asyncio.AbstractEventLoop) -> None:
        self.in_flight -= 1
        if self._closed:
            return
        t = loop.time()
        self.timer_lateness_s += (t - scheduled - self.timer_lateness_s) * LATENESS_GAIN
        late = t - due
        self.max_lateness_s = max(self.max_lateness_s, late)
        self.sum_lateness_s += late
        self.released += 1
        self.release(frame)

    def retune(self, impairment: LinkImpairment) -> None:
        """Impair frames submitted from now on by ``impairment`` (a live change: frames
        in flight keep their release time, so a shorter delay reorders them)."""
        self.impairment = impairment
        self._loss = LossProcess(impairment.loss, impairment.loss_model,
                                 impairment.mean_burst_packets, self.rng)

    def close(self) -> None:
        """Discard everything still in flight (the link went down) and anything later."""
        self._closed = True

    def stats(self) -> dict[str, float | int]:
        """Frames submitted, dropped, duplicated, released; the timer lead."""
        return {
            "submitted": self.submitted, "dropped": self.dropped, "duplicated": self.duplicated,
            "released": self.released,
            "mean_release_lateness_s": (self.sum_lateness_s / self.released
                                        if self.released else 0.0),
            "max_release_lateness_s": self.max_lateness_s,
            "timer_lead_s": min(MAX_TIMER_LEAD_S, max(0.0, self.timer_lateness_s)),
        }
