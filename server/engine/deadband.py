"""Perceptual deadband on the peer links (Hinterseer & Steinbach 2006; velocity-adaptive,
Kammerl et al. 2010), beyond the thesis's fixed 125 Hz packet rate (Ch 7.1.5).

A sender sends a due packet only if the receiver's reconstruction of the last packet it
sent (held, or extrapolated along its velocities) now differs from the fresh state by a
*perceptible* amount. Perceptible is Weber's law on the force the receiver renders: the
reconstruction error, weighed by the receiver's gains (ko·|Δx_o| + bo·|Δv_o| + kfb·(k·|Δx_h|
+ b·|Δv_h|) + kff·|Δf_ff|), against ``fraction`` of the force being felt (this site's
user force, at least ``floor_n``). Velocity-adaptive: the fraction grows with the copy's
speed (fast motion masks force changes), ``fraction·(1 + velocity_gain·|v|)``. A packet
goes out at least every ``max_interval_s`` so that a quiet link never looks silent.
Measured in ``docs/beyond.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["DeadbandConfig", "RECEIVERS", "reconstruct", "DeadbandSender"]

RECEIVERS = ("extrapolate", "hold")


@dataclass(frozen=True)
class DeadbandConfig:
    """``[deadband]`` session table; fraction 0 (the default) sends every packet."""

    fraction: float = 0.0
    velocity_adaptive: bool = True
    velocity_gain_s_per_m: float = 10.0   # the fraction doubles at 0.1 m/s
    floor_n: float = 0.05                 # the smallest force change that counts (N)
    max_interval_s: float = 0.1           # heartbeat, well under the 0.25 s silence
    receiver: str = "extrapolate"         # or "hold"
    max_extrapolation_s: float = 0.25     # extrapolate a held packet at most this far

    @property
    def enabled(self) -> bool:
        return self.fraction > 0.0


def reconstruct(pos: tuple[float, float, float], vel: tuple[float, float, float], age_s: float,
                config: DeadbandConfig) -> tuple[float, float, float]:
    """Where the receiver shows a point ``age_s`` after its packet (hold or extrapolate)."""
    if config.receiver == "hold" or age_s <= 0.0:
        return pos
    a = min(age_s, config.max_extrapolation_s)
    return (pos[0] + vel[0] * a, pos[1] + vel[1] * a, pos[2] + vel[2] * a)


def _dist(a, b) -> float:
    return math.sqrt((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 + (a[2] - b[2]) ** 2)


class DeadbandSender:
    """Send-side decision of one link direction (what the receiver will reconstruct)."""

    def __init__(self, config: DeadbandConfig, *, copy_k: float, copy_b: float, user_k: float,
                 user_b: float, kfb: float, kff: float) -> None:
        self.config = config
        self.gains = (copy_k, copy_b, kfb * user_k, kfb * user_b, kff)
        self.last = None          # (time, hip_pos, hip_vel, copy_pos, copy_vel, force)
        self.sent = self.suppressed = 0

    def error_n(self, now_s: float, hip_pos, hip_vel, copy_pos, copy_vel, force) -> float:
        """The force error the receiver would render if this packet were not sent."""
        t0, hp, hv, cp, cv, ff = self.last
        age = now_s - t0
        ko, bo, ku, bu, kff = self.gains
        return (ko * _dist(reconstruct(cp, cv, age, self.config), copy_pos) + bo * _dist(cv, copy_vel)
                + ku * _dist(reconstruct(hp, hv, age, self.config), hip_pos) + bu * _dist(hv, hip_vel)
                + kff * _dist(ff, force))

    def threshold_n(self, felt_force_n: float, speed_m_per_s: float) -> float:
        """Weber fraction of the felt force, velocity-adaptive (Kammerl et al. 2010)."""
        c = self.config
        k = c.fraction * (1.0 + c.velocity_gain_s_per_m * speed_m_per_s if c.velocity_adaptive else 1.0)
        return k * max(felt_force_n, c.floor_n)

    def should_send(self, now_s: float, hip_pos, hip_vel, copy_pos, copy_vel, force,
                    felt_force_n: float) -> bool:
        """Decide, and remember the packet if it goes out."""
        send = (self.last is None or now_s - self.last[0] >= self.config.max_interval_s - 1e-9
                or self.error_n(now_s, hip_pos, hip_vel, copy_pos, copy_vel, force)
                > self.threshold_n(felt_force_n, math.sqrt(sum(v * v for v in copy_vel))))
        if send:
            self.last = (now_s, tuple(hip_pos), tuple(hip_vel), tuple(copy_pos), tuple(copy_vel),
                         tuple(force))
            self.sent += 1
        else:
            self.suppressed += 1
        return send
