"""Who drives this site's HIP each tick, and what force goes back to the device.

Priority, re-decided every tick: a **device** with fresh data (a hardware adapter polled
in the loop, or websocket samples posted by the main process), else the viewer's
**browser** hand, else the **simulated** user (``--device sim``), else **hold** the last
sample. Fresh means younger than the stale-force rule's ``STALE_AFTER_S``; the force sent
to a device is clamped to its limit and ramped to zero as its data ages
(:mod:`cohaptic.devices.force_safety`). Hardware plugs in through :class:`HardwareDevice`.
"""

from __future__ import annotations

import math
import time
from typing import Any, Protocol, Sequence

from ...devices.force_safety import RAMP_S, STALE_AFTER_S, clamp_force, stale_force_scale
from ...devices.ws_protocol import INSIDE_BOX_STEP_M, inside_box_depth_m
from ...engine.scenarios import rest_position
from ...engine.session import Session
from ...engine.environment import SiteVE
from ...engine.users import SimulatedHand, Steerable, hold
from ...engine.vec import ZERO3, Vec3
from .sim_user import SimUser

__all__ = ["HardwareDevice", "DeviceReading", "HipInput", "SOURCES", "VELOCITY_CUTOFF_HZ"]

SOURCES = ("device", "browser", "sim", "hold")
VELOCITY_CUTOFF_HZ = 40.0   # low-pass of a differentiated device velocity


class DeviceReading(Protocol):
    """One position reading of a hardware device in the VE frame."""

    seq: int
    position_m: Sequence[float]
    velocity_m_per_s: Sequence[float]
    received_s: float          # time.monotonic() at arrival


class HardwareDevice(Protocol):
    """A device adapter polled inside the loop (``cohaptic.devices.adapter.DeviceAdapter``
    and ``SerialDevice`` satisfy it). No call may block on the device."""

    def latest(self) -> DeviceReading | None:
        """The newest reading, or ``None`` before the first."""

    def command_force(self, force_n: Sequence[float]) -> None:
        """Render ``force_n`` (VE frame, N); the adapter applies the safety rules again."""

    def status(self) -> dict[str, Any]:
        """Connection state and counters for ``GET /api/state``."""


class HipInput:
    """The HIP sources of one site and the device force of each tick.

    ``kind`` is ``"sim"`` (a simulated user), ``"ws"`` (samples from ``/ws/device``) or
    ``"hardware"`` (a :class:`HardwareDevice` given to :meth:`attach_hardware`).
    """

    def __init__(self, session: Session, site_id: int, kind: str) -> None:
        if kind not in ("sim", "ws", "hardware"):
            raise ValueError(f"unknown HIP input kind {kind!r}")
        self.kind = kind
        self.dt = session.control_period_s
        self.session_max_force_n = session.site(site_id).max_force_n
        self.hand_mass_kg = session.site(site_id).hand_mass_kg
        self.sim: SimUser | None = SimUser(session, site_id) if kind == "sim" else None
        self.start: Vec3 = (tuple(self.sim.position) if self.sim is not None  # type: ignore[assignment]
                            else rest_position(session, site_id))
        self.hardware: HardwareDevice | None = None
        self.device_attached = kind == "sim"
        self.device_max_force_n = self.session_max_force_n
        # the newest device sample (websocket or hardware)
        self.sample_seq = -1
        self.sample_t_s = 0.0
        self.sample_rx_s = -math.inf
        self.sample_pos = list(self.start)
        self.sample_vel = [0.0, 0.0, 0.0]
        self.samples = 0
        self._prev_sample: tuple[float, list[float]] | None = None
        # the viewer's hand: a simulated hand steered by the gizmo
        self.browser: Steerable | None = None
        self.browser_hand: SimulatedHand | None = None
        # what went to the device
        self.device_scale = 1.0
        self.device_force = [0.0, 0.0, 0.0]
        self.clamped = 0
        self._prev_force: Vec3 = ZERO3
        # a hardware device's first reading must not put the hand inside the box
        self.box_half_m: Vec3 = tuple(session.box.half_extents_m)   # type: ignore[assignment]
        self.hardware_arrived = False
        self.inside_box_refused = 0

    # ---------------------------------------------------------- inputs
    def attach_hardware(self, device: HardwareDevice, max_force_n: float) -> None:
        """Poll ``device`` from now on; its force limit (N) holds with the session's."""
        self.hardware = device
        self.device_max_force_n = min(max_force_n, self.session_max_force_n)
        self.hardware_arrived = False

    def on_device_link(self, attached: bool, max_force_n: float) -> None:
        """A websocket device attached (with its limit) or detached: forget old samples."""
        self.device_attached = attached
        self.device_max_force_n = min(max_force_n, self.session_max_force_n)
        self.sample_rx_s = -math.inf
        self._prev_sample = None

    def on_sample(self, seq: int, t_s: float, pos: Sequence[float],
                  vel: Sequence[float] | None, rx_s: float) -> None:
        """A websocket sample; without a velocity one is differentiated from positions."""
        if seq <= self.sample_seq and self.sample_rx_s > -math.inf:
            return                                   # older than what we hold
        if vel is None:
            vel = self._differentiate(t_s, pos)
        else:
            self._prev_sample = (t_s, list(pos))
        self.sample_seq, self.sample_t_s, self.sample_rx_s = seq, t_s, rx_s
        self.sample_pos[:] = pos
        self.sample_vel[:] = vel
        self.samples += 1

    def _differentiate(self, t_s: float, pos: Sequence[float]) -> list[float]:
        """Backward difference between samples (device time), first-order low-pass."""
        prev = self._prev_sample
        self._prev_sample = (t_s, list(pos))
        if prev is None or t_s <= prev[0]:
            return list(self.sample_vel) if prev is not None else [0.0, 0.0, 0.0]
        h = t_s - prev[0]
        alpha = 1.0 - math.exp(-2.0 * math.pi * VELOCITY_CUTOFF_HZ * h)
        v = self.sample_vel
        return [v[a] + alpha * ((pos[a] - prev[1][a]) / h - v[a]) for a in range(3)]

    def on_browser(self, target: Vec3 | None, hip_pos: Sequence[float]) -> None:
        """The viewer's gizmo moved (or was released, ``None``); a new hand starts at
        ``hip_pos`` so grabbing never makes the HIP jump."""
        if target is None:
            self.browser = self.browser_hand = None
            return
        if self.browser_hand is None:
            self.browser = Steerable(hold(hip_pos))
            self.browser_hand = SimulatedHand(mass_kg=self.hand_mass_kg, position_m=hip_pos,
                                              control_period_s=self.dt)
        assert self.browser is not None
        self.browser.target = target

    # ---------------------------------------------------------- each tick
    def source(self, now: float) -> str:
        """Who drives the HIP this tick: a device with fresh data, else the viewer's hand,
        else the simulated user, else the last sample (held)."""
        hw = self.hardware
        if hw is not None:
            s = hw.latest()
            if s is not None:
                if s.seq != self.sample_seq:
                    self.sample_seq, self.sample_rx_s = s.seq, s.received_s
                    self.sample_pos[:] = s.position_m
                    self.sample_vel[:] = s.velocity_m_per_s
                    self.samples += 1
                if time.monotonic() - s.received_s <= STALE_AFTER_S:
                    return "device"
        elif self.kind == "ws" and self.device_attached and now - self.sample_rx_s <= STALE_AFTER_S:
            return "device"
        if self.browser_hand is not None:
            return "browser"
        if self.sim is not None:
            return "sim"
        return "hold"

    def set_hip(self, site: SiteVE, src: str) -> None:
        """Give the engine this tick's HIP sample from ``src``. A hardware device's hand
        arrives only outside the box or on it (at most :data:`INSIDE_BOX_STEP_M` in);
        until then the HIP holds where it was (counted)."""
        if src == "device" and self.hardware is not None and not self.hardware_arrived:
            box = (tuple(site.box_pos), self.box_half_m)
            if inside_box_depth_m(tuple(self.sample_pos), box) > INSIDE_BOX_STEP_M:  # type: ignore[arg-type]
                self.inside_box_refused += 1
                site.set_hip(site.hip_pos, ZERO3)
                return
            self.hardware_arrived = True
        if src == "device":
            site.set_hip(self.sample_pos, self.sample_vel)
        elif src == "browser":
            assert self.browser_hand is not None
            site.set_hip(self.browser_hand.position, self.browser_hand.velocity)
        elif src == "sim":
            assert self.sim is not None
            site.set_hip(self.sim.position, self.sim.velocity)
        else:
            site.set_hip(self.sample_pos, ZERO3)

    def advance(self, src: str, user_force: Sequence[float], t_s: float,
                shared_box: Sequence[float]) -> None:
        """Step the simulated hands one period; the one driving the HIP feels the force
        rendered on the previous tick (the one-sample computation delay, eq. A.6-A.7)."""
        if self.sim is not None:
            self.sim.step(self._prev_force if src == "sim" else ZERO3, shared_box)
        if self.browser_hand is not None and self.browser is not None:
            self.browser_hand.step(self.browser.command(t_s),
                                   self._prev_force if src == "browser" else ZERO3)
        self._prev_force = (user_force[0], user_force[1], user_force[2])

    def device_output(self, user_force: Sequence[float], now: float) -> Vec3 | None:
        """The force for the device this tick: clamped to its limit, ramped out on stale
        data. Commands a hardware device itself; returns the force for a websocket device
        (``None`` when none is attached or there is none)."""
        if self.kind == "sim":
            self.device_force[:] = user_force
            self.device_scale = 1.0
            return None
        if self.hardware is not None or self.kind == "hardware":
            if self.hardware is not None:
                self.hardware.command_force(user_force)
            age = time.monotonic() - self.sample_rx_s
        else:
            if not self.device_attached or self.sample_seq < 0:
                return None
            age = now - self.sample_rx_s
        uf = user_force
        if math.sqrt(uf[0] * uf[0] + uf[1] * uf[1] + uf[2] * uf[2]) > self.device_max_force_n:
            self.clamped += 1
        scale = stale_force_scale(age, stale_after_s=STALE_AFTER_S, ramp_s=RAMP_S)
        fx, fy, fz = clamp_force(uf, self.device_max_force_n)
        f = (fx * scale, fy * scale, fz * scale)       # = safe_force(...), keeping the scale
        self.device_scale = scale
        self.device_force[:] = f
        return f if self.kind == "ws" else None

    def sample_age_s(self) -> float:
        """Age of the newest device sample (s); -1 before the first."""
        age = time.monotonic() - self.sample_rx_s
        return age if age < math.inf else -1.0
