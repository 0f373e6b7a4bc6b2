"""The emulated serial device against a real ``cohaptic site --device serial:PATH`` process:
the HIP follows the device, forces come back within the limit, every fault is survived,
and an unplug then a replug on the same stable name are survived too.

Only behaviour is asserted, never timing: the machine is shared and noisy.
"""

from __future__ import annotations

import math

import pytest

from cohaptic.client_sim.behaviours import Sine
from cohaptic.client_sim.serial_emulator import FAULTS, SerialEmulator
from cohaptic.engine import load_session
from cohaptic.engine.users import SimulatedHand, hold
from site_helpers import site_process
from test_device_site_ws import poll

pytestmark = pytest.mark.timeout(240)


def _hip_near(sp, position, tol_m: float = 3e-3) -> bool:
    hip = sp.get("/api/state")["hip_pos"]
    return all(abs(a - b) <= tol_m for a, b in zip(hip, position))


def test_serial_device_faults_unplug_and_replug(tmp_path):
    session = load_session("two-user-prediction")
    limit_n = session.site(1).max_force_n
    link = str(tmp_path / "ttyCOHAPTIC")
    centre = (0.0, -0.045, 0.0)
    emu = SerialEmulator(hand=SimulatedHand(position_m=centre),
                         behaviour=Sine(centre, (0.0, 0.012, 0.0), 0.5), link=link).start()
    try:
        with site_process(tmp_path, session=session.name, site=1, device=f"serial:{link}") as sp:
            # The HIP follows the device, and forces come back within the limit.
            assert poll(lambda: _hip_near(sp, emu.hand.position))
            ys: list[float] = []
            assert poll(lambda: ys.append(sp.get("/api/state")["hip_pos"][1]) or max(ys) - min(ys) > 0.01)
            assert poll(lambda: emu.stats.forces > 200)
            # the adapter's status is in the device section (sent by the loop at 10 Hz)
            assert poll(lambda: sp.get("/api/state")["device"].get("rx_hz", 0) > 0)
            dev = sp.get("/api/state")["device"]
            assert dev["state"] == "connected" and dev["connected"] and dev["attached"]
            assert dev["port"] == link and dev["protocol"] == "binary"
            for fault in FAULTS:                   # each fault, a burst of it: the site never stops
                emu.inject(fault, 5)
                tick = sp.get("/api/state")["tick"]
                assert poll(lambda: sp.get("/api/state")["tick"] > tick + 200)
                assert poll(lambda: _hip_near(sp, emu.hand.position))
                assert all(math.isfinite(x) for x in sp.get("/api/state")["hip_pos"])
            assert emu.stats.max_wire_force_n <= limit_n + 1e-6
            # every injected fault was rejected and counted by its reason
            assert poll(lambda: sp.get("/api/state")["device"]["rejected_total"] > 0)
            assert set(sp.get("/api/state")["device"]["rejected"]) >= {"crc", "range"}, \
                sp.get("/api/state")["device"]
            emu.stop()                              # unplug
            tick = sp.get("/api/state")["tick"]
            assert poll(lambda: sp.get("/api/state")["tick"] > tick + 500)
            assert sp.get("/api/health")["status"] == "ok"
            assert poll(lambda: "UNPLUGGED" in sp.log())
            assert poll(lambda: sp.get("/api/state")["device"]["state"] == "unplugged")
            dev = sp.get("/api/state")["device"]
            assert not dev["connected"] and not dev["attached"] and dev["unplugs"] >= 1
            replug = (0.02, -0.05, 0.0)
            emu = SerialEmulator(hand=SimulatedHand(position_m=replug), behaviour=hold(replug),
                                 link=link).start()  # replug, same stable name
            assert poll(lambda: _hip_near(sp, emu.hand.position))
            assert poll(lambda: "reconnected" in sp.log())
            assert poll(lambda: sp.get("/api/state")["device"]["state"] == "connected")
            assert sp.get("/api/state")["device"]["connects"] >= 2
            assert sp.alive()
    finally:
        emu.stop()
