"""Makers' devices on a real ``cohaptic site``: the 2DIY emulator (HaplyHAPI in the
site's loop process) and the stand-in OpenHaptics library (pyOpenHaptics there).

The device file's mapping (the 2DIY) or, with none, the device's home on the site's
rest position (the Touch) places the handle; the HIP follows it; pushing into the box brings a force back to the hand within the
limit; the device's status is in ``/api/state``; an unplug is survived and reported; a
missing vendor library is one line at start-up.
"""

from __future__ import annotations

import math
import subprocess
import sys
import time

import pytest

from cohaptic.client_sim.haply_emulator import HaplyBoardEmulator
from cohaptic.client_sim.vendor_standins import StandinHand, build_libhd
from cohaptic.devices.device_config import load_device_config
from cohaptic.engine import load_session
from cohaptic.engine.scenarios import face_contact, rest_position
from cohaptic.engine.users import SimulatedHand, hold
from site_helpers import site_process
from test_device_site_ws import poll

pytestmark = [pytest.mark.timeout(240),
              pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")]

SESSION = "two-user-prediction"


def _hip(sp) -> list[float]:
    return sp.get("/api/state")["hip_pos"]


DEVICE_FILE = """
[device]
name = "2DIY on the desk"
dof = 2
axes = [0, 1, -1]
scale = [1.0, 1.0, 1.0]
offset_m = [0.0, -0.09, 0.0]
max_force_n = 4.0
"""


def test_haply_2diy_on_a_site(tmp_path):
    """With a device file placing the 2DIY's mid-workspace between the rest position and
    the wall (away from the linkage's singular inner edge)."""
    session = load_session(SESSION)
    site = 2                       # on the box's top face: it pushes the box onto the wall below
    rest = rest_position(session, site)
    (tmp_path / "2diy.toml").write_text(DEVICE_FILE)
    cfg = load_device_config(tmp_path / "2diy.toml")
    normal = face_contact(session, site).normal         # the way this hand pushes the box
    link = str(tmp_path / "tty2DIY")
    hand = SimulatedHand(position_m=rest, stiffness_n_per_m=3000.0, damping_n_s_per_m=40.0)
    emu = HaplyBoardEmulator(config=cfg, hand=hand, behaviour=hold(rest), link=link).start()
    try:
        with site_process(tmp_path, session=SESSION, site=site, device=f"haply-2diy:{link}",
                          extra_args=["--device-file", str(tmp_path / "2diy.toml")]) as sp:
            assert poll(lambda: sp.get("/api/state")["device"].get("state") == "connected")
            dev = sp.get("/api/state")["device"]
            assert dev["kind"] == "haply-2diy" and dev["attached"] and dev["port"] == link
            assert dev["name"] == "2DIY on the desk" and dev["max_force_n"] == 4.0
            # the handle where the device file puts the rest position reads as the rest position
            assert poll(lambda: math.dist(_hip(sp), rest) < 1e-3), (_hip(sp), rest)
            assert poll(lambda: sp.get("/api/state")["device"]["device_position"][:2]
                        == pytest.approx(cfg.to_device(rest)[:2], abs=1e-3))
            # the hand moves the handle 2 cm sideways: the HIP follows
            side = (rest[0] + 0.02, rest[1], rest[2])
            emu.behaviour = hold(side)
            assert poll(lambda: math.dist(_hip(sp), side) < 1e-3), (_hip(sp), side)
            # push the box down onto the wall and 5 mm into it: the site's force comes back
            # through HaplyHAPI's torques, pushing the hand out of the box, within the limit
            emu.behaviour = hold(rest)
            assert poll(lambda: math.dist(_hip(sp), rest) < 1e-3)
            top_on_wall = session.wall.surface_y_m + 2 * session.box.half_extents_m[1]
            into = (rest[0], top_on_wall - 0.005, rest[2])
            steps = 40                  # slowly (4 cm/s): the hand pushes the box ahead of it
            for k in range(1, steps + 1):
                emu.behaviour = hold(tuple(r + (i - r) * k / steps for r, i in zip(rest, into)))
                time.sleep(0.05)
            seen: list = []
            assert poll(lambda: seen.append(emu.force_n) or
                        sum(f * n for f, n in zip(emu.force_n, normal)) < -0.3), seen[-3:]
            # what the site sends is within the limit, and so is what the hand feels
            # (through HaplyHAPI's Jacobian at the reading's angles: a few per cent)
            for _ in range(20):
                st = sp.get("/api/state")["device"]
                assert math.hypot(*st["force_n"]) <= 4.0 + 1e-9
                assert math.hypot(*emu.force_n) <= 4.0 * 1.05
                time.sleep(0.02)
            st = sp.get("/api/state")["device"]
            assert st["frames"] > 0 and len(st["angles_deg"]) == 2
            # unplug: the site keeps running and says so
            emu.stop()
            assert poll(lambda: sp.get("/api/state")["device"]["state"] == "unplugged")
            assert poll(lambda: "UNPLUGGED" in sp.log())
            assert not sp.get("/api/state")["device"]["attached"]
            assert sp.get("/api/health")["status"] == "ok"
            # replug on the same name
            emu = HaplyBoardEmulator(config=cfg, hand=SimulatedHand(position_m=side),
                                     behaviour=hold(side), link=link).start()
            assert poll(lambda: sp.get("/api/state")["device"]["state"] == "connected")
            assert poll(lambda: math.dist(_hip(sp), side) < 1e-3)
            assert sp.alive()
    finally:
        emu.stop()


def test_touch_through_pyopenhaptics_on_a_site(tmp_path, monkeypatch):
    session = load_session(SESSION)
    rest = rest_position(session, 1)
    lib = build_libhd(tmp_path / "openhaptics")
    hand = StandinHand.in_folder(tmp_path)
    monkeypatch.setenv("LD_LIBRARY_PATH", str(lib))     # how libHD.so is found, as for the real one
    for k, v in hand.env().items():
        monkeypatch.setenv(k, v)
    hand.set((10.0, -5.0, 0.0))                         # mm, Touch frame
    with site_process(tmp_path, session=SESSION, site=1, device="touch") as sp:
        assert poll(lambda: sp.get("/api/state")["device"].get("state") == "connected")
        want = (rest[0] + 0.010, rest[1] - 0.005, rest[2])
        assert poll(lambda: math.dist(_hip(sp), want) < 1e-4), (_hip(sp), want)
        assert sp.get("/api/state")["device"]["kind"] == "touch"
        hand.set((0.0, 0.0, 0.0), unplugged=True)
        assert poll(lambda: sp.get("/api/state")["device"]["state"] == "unplugged")
        hand.set((0.0, 0.0, 0.0))
        assert poll(lambda: sp.get("/api/state")["device"]["state"] == "connected")
        assert poll(lambda: math.dist(_hip(sp), rest) < 1e-4)


def test_missing_library_is_one_line_at_start(tmp_path):
    out = subprocess.run([sys.executable, "-m", "cohaptic.cli", "site", "--session", SESSION, "--site", "1",
                          "--device", "forcedimension", "--no-viewer"], cwd=tmp_path, capture_output=True,
                         text=True, timeout=60,
                         env={"PATH": "/usr/bin:/bin", "HOME": str(tmp_path), "FDSDK": str(tmp_path)})
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "Force Dimension SDK" in lines[0] and "FDSDK" in lines[0], out.stderr
