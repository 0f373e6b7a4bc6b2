"""The serial adapter against the emulated device, through real pseudo-terminals.

No timing assertions: every check waits (with a generous timeout) for a condition.
"""

from __future__ import annotations

import logging
import math
import time

import pytest

from cohaptic.client_sim.serial_emulator import SerialEmulator
from cohaptic.devices.device_config import DeviceConfig
from cohaptic.devices.serial_device import SerialDevice
from cohaptic.engine.users import SimulatedHand, hold

TIMEOUT_S = 10.0


def wait_until(pred, *, poke=None, timeout_s=TIMEOUT_S):
    """Poll ``pred`` (calling ``poke`` each round, like a site loop) until true."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if poke is not None:
            poke()
        if pred():
            return True
        time.sleep(0.002)
    return False


def config(protocol, **over):
    # Device in millimetres, y flipped, offset: the mapping is exercised end to end.
    kw = dict(protocol=protocol, dof=2, scale=(0.001, -0.001, 1.0), offset_m=(0.0, 0.01, 0.0),
              max_force_n=3.0, workspace_m=((-0.1, -0.1, 0.0), (0.1, 0.1, 0.0)))
    kw.update(over)
    return DeviceConfig(**kw)


def pair(protocol, *, target=(0.02, -0.03, 0.0), link=None, **over):
    cfg = config(protocol, **over)
    hand = SimulatedHand(position_m=target)
    emu = SerialEmulator(config=cfg, hand=hand, behaviour=hold(target), link=link).start()
    dev = SerialDevice(emu.path, cfg, reopen_interval_s=0.05).start()
    return emu, dev


def near(a, b, tol):
    return all(abs(x - y) <= tol for x, y in zip(a, b))


@pytest.mark.parametrize("protocol", ["binary", "text"])
def test_hip_follows_device_and_forces_are_clamped(protocol):
    emu, dev = pair(protocol)
    try:
        assert dev.wait_connected(TIMEOUT_S)
        assert wait_until(lambda: dev.latest() is not None and near(dev.latest().position_m, emu.hand.position, 1e-3))
        # Ask for 10 N along +y; the limit is 3 N; the simulated hand is pushed by what arrives.
        push = lambda: dev.command_force((0.0, 10.0, 0.0))  # noqa: E731
        assert wait_until(lambda: emu.force_n[1] > 2.9, poke=push)
        assert math.hypot(*emu.force_n) <= 3.0 + 1e-6
        # The hand moves under 3 N against its arm (100 N/m): +30 mm from -30 mm, and the
        # adapter's HIP follows it in VE metres through the mm/flip/offset mapping.
        assert wait_until(lambda: emu.hand.position[1] > -0.005, poke=push)
        assert wait_until(lambda: near(dev.latest().position_m, emu.hand.position, 2e-3), poke=push)
        st = dev.status()
        assert st["state"] == "connected" and st["protocol"] == protocol and st["frames"] > 0
        assert st["rejected_total"] == 0 and emu.rejected == {}
    finally:
        dev.stop()
        emu.stop()


@pytest.mark.parametrize("protocol", ["binary", "text"])
@pytest.mark.parametrize("fault, reasons", [
    ("garbage", {"garbage", "size", "truncated"}),
    ("bad-crc", {"crc", "format"}),
    ("truncated", {"truncated"}),
    ("nan", {"non_finite"}),
    ("out-of-range", {"range"}),
])
def test_each_fault_is_rejected_counted_and_survived(protocol, fault, reasons):
    emu, dev = pair(protocol)
    try:
        assert wait_until(lambda: dev.status()["frames"] > 20)
        emu.inject(fault, 5)
        assert wait_until(lambda: sum(dev.status()["rejected"].get(r, 0) for r in reasons) >= 1)
        before = dev.status()["frames"]
        assert wait_until(lambda: dev.status()["frames"] > before + 50)   # the site never stops
        assert near(dev.latest().position_m, emu.hand.position, 2e-3)
        assert set(dev.status()["rejected"]) <= reasons | {"garbage"}
    finally:
        dev.stop()
        emu.stop()


def test_bad_crc_burst_counts_each_frame():
    emu, dev = pair("binary")
    try:
        assert wait_until(lambda: dev.status()["frames"] > 20)
        emu.inject("bad-crc", 25)
        assert wait_until(lambda: dev.status()["rejected"].get("crc", 0) >= 25)
        assert dev.status()["rejected"]["crc"] == 25
    finally:
        dev.stop()
        emu.stop()


def test_stale_positions_ramp_force_to_zero_and_back():
    emu, dev = pair("binary")
    push = lambda: dev.command_force((0.0, 2.0, 0.0))  # noqa: E731
    try:
        assert wait_until(lambda: emu.force_n[1] > 1.9, poke=push)
        emu.pause(1.0)                     # positions stop; the site keeps commanding 2 N
        assert wait_until(lambda: dev.status()["stale"] and emu.force_n == (0.0, 0.0, 0.0), poke=push)
        assert dev.status()["force_n"] == [0.0, 0.0, 0.0]
        assert wait_until(lambda: emu.force_n[1] > 1.9, poke=push)        # positions resume
    finally:
        dev.stop()
        emu.stop()


def test_stalled_site_commands_also_ramp_to_zero():
    emu, dev = pair("text")
    try:
        assert wait_until(lambda: emu.force_n[1] > 1.9, poke=lambda: dev.command_force((0, 2.0, 0)))
        # No more command_force calls (a stalled haptic loop): the writer fades it out.
        assert wait_until(lambda: emu.force_n == (0.0, 0.0, 0.0))
    finally:
        dev.stop()
        emu.stop()


def test_unplug_then_replug_on_a_stable_name(tmp_path, caplog):
    link = str(tmp_path / "ttyHAPTIC")
    emu, dev = pair("binary", link=link)
    caplog.set_level(logging.INFO, logger="cohaptic.devices")
    try:
        assert wait_until(lambda: dev.status()["frames"] > 20)
        emu.stop()                                       # unplug
        assert wait_until(lambda: dev.status()["state"] == "unplugged")
        st = dev.status()
        assert st["unplugs"] == 1 and not st["connected"] and st["last_error"]
        assert any("UNPLUGGED" in r.getMessage() for r in caplog.records)
        dev.command_force((0.0, 1.0, 0.0))               # must not raise or block
        emu = SerialEmulator(config=dev.config, hand=SimulatedHand(position_m=(0.05, 0.0, 0.0)),
                             behaviour=hold((0.05, 0.0, 0.0)), link=link).start()   # replug
        assert wait_until(lambda: dev.status()["state"] == "connected")
        assert wait_until(lambda: near(dev.latest().position_m, (0.05, 0.0, 0.0), 1e-3))
        assert dev.status()["connects"] == 2
        assert any("reconnected" in r.getMessage() for r in caplog.records)
    finally:
        dev.stop()
        emu.stop()


def test_device_may_be_plugged_in_after_start(tmp_path):
    link = str(tmp_path / "ttyLATE")
    cfg = config("text")
    dev = SerialDevice(link, cfg, reopen_interval_s=0.05).start()
    try:
        assert dev.latest() is None and dev.status()["state"] == "connecting"
        emu = SerialEmulator(config=cfg, link=link).start()
        try:
            assert wait_until(lambda: dev.latest() is not None)
        finally:
            emu.stop()
    finally:
        dev.stop()


def test_a_second_adapter_cannot_grab_the_same_port():
    emu, dev = pair("binary")
    assert dev.wait_connected(TIMEOUT_S)
    other = SerialDevice(emu.path, dev.config, reopen_interval_s=0.05).start()
    try:
        assert wait_until(lambda: dev.status()["frames"] > 20)
        assert wait_until(lambda: (other.status()["last_error"] or "").startswith("open failed"))
        assert other.status()["state"] == "connecting" and other.latest() is None
    finally:
        other.stop()
        dev.stop()
        emu.stop()
