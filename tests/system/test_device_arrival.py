"""A device's hand never arrives inside the box: its first sample and a re-homed device's
are checked against the box (``device:inside_box``), and ``null`` is refused
(``device:null``, docs/device-protocol.md). One real site, ``--device ws``, on loopback."""

from __future__ import annotations

import asyncio
import json
import math

import pytest
import websockets

from cohaptic.devices.ws_protocol import INSIDE_BOX_STEP_M, encode_hello
from cohaptic.engine import load_session
from site_helpers import TOKEN, site_process, wait_until

pytestmark = pytest.mark.timeout(180)

SESSION = load_session("two-user-prediction")
HALF = SESSION.box.half_extents_m
WORKSPACE = ((-0.3, -0.3, -0.3), (0.3, 0.3, 0.3))


class Device:
    """A raw ``/ws/device`` client: one sample every 5 ms of wall time, 1 ms of device time (a jump stays a jump)."""

    def __init__(self, ws) -> None:
        self.ws, self.seq = ws, 0

    async def send(self, pos, **extra) -> None:
        self.seq += 1
        msg = {"type": "sample", "seq": self.seq, "t_s": self.seq * 0.001,
               "position_m": list(pos), **extra}
        await self.ws.send(json.dumps(msg))
        await asyncio.sleep(0.005)


def _counts(sp) -> dict:
    return sp.get("/api/metrics")["rejected"]


def test_a_hand_never_arrives_inside_the_box(tmp_path):
    with site_process(tmp_path, session="two-user-prediction", site=1, device="ws") as sp:
        box = sp.get("/api/state")["box_pos"]
        centre = tuple(box)
        # on the -x face (every scenario's hand starts on a face), one step in, and deeper
        face = (box[0] - HALF[0], box[1], box[2])
        deep = (box[0] - HALF[0] + 2 * INSIDE_BOX_STEP_M, box[1], box[2])
        far = (box[0] - HALF[0] - 0.1, box[1], box[2])

        async def run() -> None:
            async with websockets.connect(sp.ws_url("/ws/device")) as ws:
                await ws.send(encode_hello(token=TOKEN, name="arrival", dof=3,
                                           workspace_m=WORKSPACE, max_force_n=5.0, rate_hz=200.0))
                assert json.loads(await ws.recv())["type"] == "welcome"
                dev = Device(ws)
                await dev.send(centre)                             # the first sample: in the box
                await dev.send(deep)
                await asyncio.to_thread(wait_until, lambda: _counts(sp).get(
                    "device:inside_box", 0) >= 2, 20.0, "two arrivals refused")
                await dev.send(face, velocity_m_per_s=None)        # null: refused
                await asyncio.to_thread(wait_until, lambda: _counts(sp).get("device:null", 0) >= 1,
                                        20.0, "the null refused")
                await dev.send(face)                               # on the face: taken
                await asyncio.to_thread(wait_until, lambda: math.dist(
                    sp.get("/api/state")["hip_pos"], face) < 1e-6, 20.0, "the hand on the face")
                # a re-homing into the box: agreeing samples at the centre, never taken
                for _ in range(15):                 # some may be coalesced on a busy machine
                    await dev.send(centre)
                try:
                    await asyncio.to_thread(wait_until, lambda: _counts(sp).get(
                        "device:inside_box", 0) >= 3, 20.0, "the re-homing into the box refused")
                except AssertionError as exc:
                    raise AssertionError(f"{exc}: {_counts(sp)}") from None
                state = sp.get("/api/state")
                assert math.dist(state["hip_pos"], face) < 1e-6
                assert math.dist(state["box_pos"], box) < 2e-3          # nothing struck it
                print(f"re-homing into the box: hand held on the face, box moved "
                      f"{math.dist(state['box_pos'], box) * 1e3:.3f} mm; {_counts(sp)}")
                # a re-homing outside the box is taken after the agreeing samples
                for _ in range(15):
                    await dev.send(far)
                await asyncio.to_thread(wait_until, lambda: math.dist(
                    sp.get("/api/state")["hip_pos"], far) < 1e-6, 20.0, "the re-homed hand")

        asyncio.run(run())
        counts = _counts(sp)
        assert counts.get("device:jump", 0) >= 2 and counts["device:inside_box"] >= 3
