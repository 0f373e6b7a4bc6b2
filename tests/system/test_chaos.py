"""Chaos test (bounded, about three minutes): three real sites of the three-user session
(``--device sim --emulate-links``) are crashed, frozen and attacked, and the mesh must
come back as the users feel it: the peers *take* the packets again (the newest accepted
packet's age at the receiving loop), the couplers fade back in, every box stays in the
workspace.

1. kill -9 a site after at least 40 s of uptime and restart it: its peers take its
   packets again within 5 s of it answering (before the epoch, as long as it had run);
2. SIGSTOP a site for 3 s: the others stay stable (their loops as fast as before, their
   boxes in the workspace, their own link engaged) and it rejoins;
3. a hostile peer with the token, claiming to be site 1 (its hello signed with the key any
   token holder can make), dials sites 2 and 3 to send copies at 1e9 m: refused as a
   ``duplicate`` of the live site 1 before a frame is taken, every box stays in the
   workspace, the mesh is heard throughout (a 1e9 m frame on a link: ``peer:range``,
   ``test_bridge_loopback.py``).

4. a websocket to site 1's viewer sends the Scheme dropdown's update without unlocking:
   refused, no site's scheme changes (the viewer's own tests: ``test_viewer_lock.py``).
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import time
from typing import Any, Callable

import pytest
import websockets

from cohaptic.bridge.frames import encode_packet_frame
from cohaptic.bridge.handshake import encode_hello
from cohaptic.bridge.identity import sign_hello
from cohaptic.security.site_secrets import link_secret
from cohaptic.engine import load_session
from cohaptic.engine.limits import limits_for
from cohaptic.engine.packet import PeerPacket
from site_helpers import TOKEN, SiteProcess, free_port, start_site, wait_healthy

pytestmark = [pytest.mark.timeout(300), pytest.mark.chaos]

SESSION = load_session("three-user")
LIMITS = limits_for(SESSION)
IDS = (1, 2, 3)
UPTIME_S = 40.0           # the restarted site must have run this long (the defect scaled with it)
TAKEN_AGE_S = 0.2         # a peer whose newest accepted packet is this young is heard
BACK_S = 5.0


def poll(fn: Callable[[], Any], timeout_s: float, what: str, every_s: float = 0.1) -> float:
    """Seconds until ``fn()`` is true; fails with ``what`` after ``timeout_s``."""
    t0 = time.monotonic()
    last: Any = None
    while time.monotonic() - t0 < timeout_s:
        try:
            last = fn()
            if last:
                return time.monotonic() - t0
        except Exception as exc:          # a site restarting
            last = exc
        time.sleep(every_s)
    raise AssertionError(f"{what}: not within {timeout_s} s (last: {last!r})")


class Mesh:
    def __init__(self, tmp_path) -> None:
        self.tmp_path = tmp_path
        self.ports = {i: free_port() for i in IDS}
        self.viewer_port = free_port()            # site 1 runs its viewer
        self.sites: dict[int, SiteProcess] = {}

    def start(self, i: int, wait: bool = True) -> SiteProcess:
        peers = {j: f"ws://127.0.0.1:{self.ports[j]}" for j in IDS if j != i}
        extra = ["--emulate-links"] + (["--viewer-port", str(self.viewer_port)] if i == 1 else [])
        sp = start_site(self.tmp_path, session=SESSION.name, site=i, device="sim",
                        api_port=self.ports[i], peers=peers, extra_args=extra, viewer=i == 1,
                        wait=wait)
        self.sites[i] = sp
        return sp

    def view(self, i: int) -> dict[int, dict]:
        """Site i's loop's view of each peer: age of the newest packet taken, weight."""
        return {p["site_id"]: p for p in self.sites[i].get("/api/state")["peers"]}

    def hears(self, i: int, j: int) -> bool:
        p = self.view(i)[j]
        return 0.0 <= p["age_s"] < TAKEN_AGE_S

    def engaged(self, ids=IDS) -> bool:
        return all(self.view(i)[j]["weight"] == 1.0 for i in ids for j in ids if j != i)

    def boxes_inside(self, ids=IDS) -> bool:
        lo, hi = LIMITS.workspace_min_m, LIMITS.workspace_max_m
        for i in ids:
            box = self.sites[i].get("/api/state")["box_pos"]
            assert all(a <= c <= b for c, a, b in zip(box, lo, hi)), (i, box)
        return True

    def rejected(self, i: int) -> dict[str, int]:
        return self.sites[i].get("/api/metrics")["rejected"]


@pytest.fixture(scope="module")
def mesh(tmp_path_factory):
    m = Mesh(tmp_path_factory.mktemp("chaos"))
    try:
        for i in IDS:
            m.start(i, wait=False)
        for sp in m.sites.values():
            wait_healthy(sp)
        m.started_s = time.monotonic()
        poll(lambda: all(m.hears(i, j) for i in IDS for j in IDS if j != i), 60.0,
             "every site hears every other")
        yield m
    finally:
        for sp in m.sites.values():
            sp.stop()


def test_a_site_killed_after_40_s_is_heard_again_within_5_s_of_its_restart(mesh):
    wait_s = UPTIME_S - (time.monotonic() - mesh.started_s)
    if wait_s > 0:
        time.sleep(wait_s)
    sp = mesh.sites[3]
    os.killpg(sp.proc.pid, signal.SIGKILL)            # the site and its loop: a crash
    sp.proc.wait(10)
    sp.client.close()
    poll(lambda: not mesh.hears(1, 3) and not mesh.hears(2, 3), 5.0, "site 3 silent")
    mesh.start(3)                                      # answers /api/health from here
    taken = {i: poll(lambda i=i: mesh.hears(i, 3), BACK_S, f"site {i} takes site 3's packets")
             for i in (1, 2)}
    print(f"restarted site 3 heard again after {taken} s")
    for i in (1, 2):                                   # through the new epoch, not by luck
        assert mesh.sites[i].get("/api/metrics")["sync"]["order_resets"] >= 1
    poll(lambda: mesh.view(1)[3]["weight"] > 0.0 and mesh.view(2)[3]["weight"] > 0.0, BACK_S,
         "site 3's couplers fading back in")
    assert mesh.boxes_inside()


def test_a_site_frozen_for_3_s_leaves_the_others_stable_and_rejoins(mesh):
    poll(lambda: mesh.engaged((1, 3)), 20.0, "sites 1 and 3 engaged before the freeze")
    rate_before = {i: mesh.sites[i].get("/api/metrics")["loop"]["rate_hz"] for i in (1, 3)}
    frozen = mesh.sites[2]
    os.killpg(frozen.proc.pid, signal.SIGSTOP)
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 3.0:
            assert mesh.boxes_inside((1, 3))
            time.sleep(0.2)
        for i in (1, 3):
            loop = mesh.sites[i].get("/api/metrics")["loop"]
            # on time as before the freeze (the shared machine sets the absolute rate)
            assert loop["running"] and loop["rate_hz"] > 0.8 * rate_before[i], (i, loop, rate_before)
        assert mesh.view(1)[3]["weight"] == 1.0 and mesh.view(3)[1]["weight"] == 1.0
    finally:
        os.killpg(frozen.proc.pid, signal.SIGCONT)
    for i in (1, 3):
        poll(lambda i=i: mesh.hears(i, 2), BACK_S, f"site {i} takes site 2's packets again")
    poll(lambda: mesh.hears(2, 1) and mesh.hears(2, 3), BACK_S, "site 2 takes its peers' packets")
    assert mesh.boxes_inside()


async def _attack(port: int, site: int, duration_s: float) -> tuple[int, int]:
    """Site 1, as far as the token can tell (it has the token, the fingerprint and the
    token-derived pair key), to send copies a billion metres away at the packet rate;
    redials when refused or closed. (refused hellos, frames sent)."""
    fp = json.loads(await asyncio.to_thread(_get, port, "/api/session"))["fingerprint"]
    refused, sent, t0 = 0, 0, time.monotonic()
    while time.monotonic() - t0 < duration_s:
        try:
            async with websockets.connect(f"ws://127.0.0.1:{port}/ws/peer") as ws:
                hello, _ = sign_hello(encode_hello(1, fp, TOKEN, SESSION.name, 12345),
                                      link_secret(1, site, TOKEN), site)
                await ws.send(hello)
                reply = json.loads(await ws.recv())
                if reply["type"] == "refuse":
                    assert reply["reason"] == "duplicate", reply
                    refused += 1
                    await asyncio.sleep(0.05)
                    continue
                while time.monotonic() - t0 < duration_s:
                    sent += 1
                    far = (1e9, 0.0, 0.0)
                    pkt = PeerPacket(1, 10**6 + sent, sent * 0.008, far, (0.0, 0.0, 0.0), far,
                                     (0.0, 0.0, 0.0))
                    await ws.send(encode_packet_frame(sent, time.monotonic(), -1.0, 0.0,
                                                      pkt.to_bytes(), 12345))
                    await asyncio.sleep(0.008)
        except (websockets.ConnectionClosed, OSError):
            await asyncio.sleep(0.05)
    return refused, sent


def _get(port: int, path: str) -> str:
    import httpx

    return httpx.get(f"http://127.0.0.1:{port}{path}", timeout=10).text


def test_an_impostor_as_site_1_is_refused_moves_no_box_and_the_mesh_stays(mesh):
    poll(lambda: all(mesh.hears(i, j) for i in IDS for j in IDS if j != i), 20.0, "mesh up")

    async def attack() -> list[tuple[int, int]]:
        jobs = [asyncio.create_task(_attack(mesh.ports[j], j, 3.0)) for j in (2, 3)]
        watch_until = time.monotonic() + 3.0
        while time.monotonic() < watch_until:
            await asyncio.to_thread(mesh.boxes_inside)
            await asyncio.sleep(0.1)
        return list(await asyncio.gather(*jobs))

    results = asyncio.run(attack())
    refused, sent = sum(r for r, _ in results), sum(n for _, n in results)
    assert refused > 10 and sent == 0                 # never taken: no frame sent
    for j in (2, 3):
        assert mesh.rejected(j).get("peer:refused_duplicate", 0) > 0
    back = poll(lambda: mesh.boxes_inside() and all(mesh.hears(i, j) for i in IDS for j in IDS
                                                    if j != i), BACK_S, "the mesh heard again")
    poll(lambda: all(mesh.view(i)[j]["weight"] > 0.0 for i in IDS for j in IDS if j != i),
         BACK_S, "every coupler engaging again")
    print(f"the impostor was refused {refused} times; the mesh was heard {back:.2f} s after")
    assert mesh.boxes_inside()


def test_a_viewer_session_change_without_unlocking_is_refused(mesh):
    from cohaptic.viewer.headless import RawGuiClient

    def schemes() -> set[str]:
        return {mesh.sites[i].get("/api/state")["scheme"] for i in IDS}

    assert schemes() == {SESSION.scheme}

    async def attack() -> None:
        async with RawGuiClient(mesh.viewer_port) as c:
            dropdown = await c.element("Scheme", timeout_s=60.0)
            await c.update(dropdown, value="distributed")     # what the dropdown sends
            await asyncio.sleep(2.0)                           # long enough to have landed

    asyncio.run(attack())
    assert schemes() == {SESSION.scheme}                       # no site changed
    assert mesh.boxes_inside()
