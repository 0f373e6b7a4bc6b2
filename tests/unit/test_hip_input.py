"""The HIP input: device > browser hand > simulated user > hold, re-decided each tick by
data age; the device force clamped to its limit and ramped to zero from 20 ms to 40 ms of
age; a hardware adapter plugged in through ``poll``/``command_force``-style calls."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import pytest

from cohaptic.devices.force_safety import RAMP_S, STALE_AFTER_S
from cohaptic.engine import load_session
from cohaptic.engine.environment import SiteVE
from cohaptic.site.loop.hip_input import HipInput

SESSION = load_session("two-user-prediction")


@dataclass
class Reading:
    seq: int
    position_m: tuple
    velocity_m_per_s: tuple
    received_s: float


class FakeHardware:
    """A device adapter: the newest reading, and every force it was commanded."""

    def __init__(self) -> None:
        self.reading: Reading | None = None
        self.forces: list[tuple] = []

    def latest(self):
        return self.reading

    def command_force(self, force_n) -> None:
        self.forces.append(tuple(force_n))

    def status(self) -> dict:
        return {"state": "connected"}


def test_websocket_device_drives_only_while_fresh():
    hip = HipInput(SESSION, 1, "ws")
    now = time.monotonic()
    assert hip.source(now) == "hold"                     # nothing attached
    hip.on_device_link(True, 3.0)
    hip.on_sample(1, 0.0, (0.01, 0.02, 0.0), (0.0, 0.0, 0.0), now)
    assert hip.source(now) == "device"
    assert hip.source(now + STALE_AFTER_S * 0.9) == "device"
    assert hip.source(now + STALE_AFTER_S * 1.1) == "hold"
    hip.on_browser((0.0, 0.05, 0.0), hip_pos=(0.01, 0.02, 0.0))
    assert hip.source(now + STALE_AFTER_S * 1.1) == "browser"   # stale device: the gizmo
    assert hip.source(now) == "device"                           # fresh device wins


def test_browser_hand_overrides_the_simulated_user_until_released():
    hip = HipInput(SESSION, 1, "sim")
    now = time.monotonic()
    assert hip.source(now) == "sim"
    hip.on_browser((0.0, 0.05, 0.0), hip_pos=hip.start)
    assert hip.source(now) == "browser"
    hip.on_browser(None, hip_pos=hip.start)
    assert hip.source(now) == "sim"


def test_browser_hand_is_pulled_to_the_gizmo_from_where_the_hip_was():
    hip = HipInput(SESSION, 1, "ws")
    start, target = (0.0, 0.1, 0.0), (0.03, 0.1, 0.0)
    hip.on_browser(target, hip_pos=start)
    site = SiteVE(SESSION, 1, hip_pos=start)
    xs = []
    for k in range(1500):                                # 1.5 s, no contact up there
        hip.set_hip(site, "browser")
        hip.advance("browser", (0.0, 0.0, 0.0), k * 1e-3, (0.0, 0.0, 0.0))
        xs.append(hip.browser_hand.position[0])
    assert xs[0] == pytest.approx(0.0, abs=1e-4)         # no jump when grabbed
    assert xs[-1] == pytest.approx(0.03, abs=2e-3)       # arrived at the gizmo
    assert max(xs) < 0.03 * 1.5                          # without a wild overshoot


@pytest.mark.parametrize("age_s,scale", [(0.0, 1.0), (STALE_AFTER_S, 1.0),
                                         (STALE_AFTER_S + RAMP_S / 2, 0.5),
                                         (STALE_AFTER_S + RAMP_S, 0.0), (1.0, 0.0)])
def test_websocket_force_is_clamped_then_ramped_by_age(age_s, scale):
    hip = HipInput(SESSION, 1, "ws")
    now = time.monotonic()
    hip.on_device_link(True, 2.0)
    hip.on_sample(1, 0.0, (0.0, 0.0, 0.0), None, now - age_s)
    f = hip.device_output((30.0, 40.0, 0.0), now)        # 50 N asked, 2 N allowed
    assert math.hypot(*f) == pytest.approx(2.0 * scale, abs=0.05)
    if scale:
        assert f[1] / f[0] == pytest.approx(40.0 / 30.0)  # direction kept
    assert hip.clamped == 1


def test_no_force_for_a_websocket_device_before_its_first_sample():
    hip = HipInput(SESSION, 1, "ws")
    hip.on_device_link(True, 2.0)
    assert hip.device_output((1.0, 0.0, 0.0), time.monotonic()) is None


def test_hardware_device_is_polled_and_commanded():
    hip = HipInput(SESSION, 1, "hardware")
    dev = FakeHardware()
    hip.attach_hardware(dev, 100.0)                      # the session's limit holds
    assert hip.device_max_force_n == SESSION.site(1).max_force_n
    now = time.monotonic()
    assert hip.source(now) == "hold"                     # no reading yet
    dev.reading = Reading(5, (0.01, 0.0, 0.0), (0.1, 0.0, 0.0), now)
    assert hip.source(now) == "device" and hip.sample_pos == [0.01, 0.0, 0.0]
    assert hip.device_output((1.0, 2.0, 3.0), now) is None   # nothing for the socket ...
    assert dev.forces == [(1.0, 2.0, 3.0)]                   # ... the adapter got it
    dev.reading = Reading(5, (0.01, 0.0, 0.0), (0.1, 0.0, 0.0), now - 2 * STALE_AFTER_S)
    assert hip.source(now) == "hold"                     # same reading, now stale
