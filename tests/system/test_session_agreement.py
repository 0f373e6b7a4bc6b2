"""One check for every change, agreed by every site: three real ``cohaptic site`` processes.

The mesh (three-user, ``--device sim``) starts once; the tests run in file order: an
unstable local gain at site 1 is refused with the radius the offline analysis gives; a good
change is applied at all three sites at one announced tick; with site 1 killed, a change is
refused (503) and nothing is half-applied; and an impostor holding the token, dialing site 3
as the dead site 1, cannot get an unstable gain through ``/ws/peer`` (a proposal is voted
down, a plain announcement refused), nor a change by going silent mid-vote.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import os
import signal
import time
from typing import Any

import pytest
import websockets

from cohaptic.analysis import spectral_radius
from cohaptic.analysis.model import build_model
from cohaptic.bridge.frames import encode_packet_frame
from cohaptic.bridge.handshake import encode_hello
from cohaptic.bridge.identity import sign_hello
from cohaptic.engine import load_session
from cohaptic.engine.packet import PeerPacket
from cohaptic.engine.session import parse_session
from cohaptic.security.site_secrets import link_secret
from site_helpers import TOKEN, SiteProcess, free_port, start_site, wait_healthy, wait_until

pytestmark = pytest.mark.timeout(600)

SESSION = load_session("three-user")
IDS = (1, 2, 3)
UNSTABLE_LOCAL = {"site": 1, "local_stiffness_n_per_m": 20000.0}


class Mesh:
    def __init__(self, tmp_path) -> None:
        self.tmp_path = tmp_path
        self.ports = {i: free_port() for i in IDS}
        self.sites: dict[int, SiteProcess] = {}

    def start(self, i: int) -> SiteProcess:
        peers = {j: f"ws://127.0.0.1:{self.ports[j]}" for j in IDS if j != i}
        sp = start_site(self.tmp_path, session="three-user", site=i, device="sim",
                        api_port=self.ports[i], peers=peers, wait=False)
        self.sites[i] = sp
        return sp

    def put(self, i: int, path: str, body: dict) -> Any:
        # the stability analysis behind a change can take seconds on a loaded machine
        return self.sites[i].client.put(path, json=body, timeout=150.0,
                                        headers=self.sites[i].auth())

    def fingerprints(self, ids=IDS) -> dict[int, str]:
        return {i: self.sites[i].get("/api/session")["fingerprint"] for i in ids}

    def connected(self, i: int, j: int) -> bool:
        return any(p["site"] == j and p["connected"] for p in self.sites[i].get("/api/peers"))


@pytest.fixture(scope="module")
def mesh(tmp_path_factory):
    m = Mesh(tmp_path_factory.mktemp("agreement"))
    try:
        for i in IDS:
            m.start(i)
        for sp in m.sites.values():
            wait_healthy(sp)
        wait_until(lambda: all("analysis ready" in sp.log() for sp in m.sites.values()), 300.0,
                   "every site's analysis import", poll_s=0.2)
        wait_until(lambda: all(m.connected(i, j) for i in IDS for j in IDS if i != j), 60.0,
                   "all six link ends", poll_s=0.2)
        yield m
    finally:
        for sp in m.sites.values():
            sp.stop()


def _with_local(session, site: int, k: float):
    return session.replace(sites=tuple(dataclasses.replace(s, local_stiffness_n_per_m=k)
                                       if s.site_id == site else s for s in session.sites))


def test_an_unstable_local_gain_at_site_1_is_refused_with_its_radius(mesh):
    before = mesh.fingerprints()
    r = mesh.put(3, "/api/session/gains", UNSTABLE_LOCAL)
    assert r.status_code == 409, r.text
    detail = r.json()["detail"]
    # the configuration the old check never built: user 1 coupled alone
    offline = _with_local(SESSION, 1, UNSTABLE_LOCAL["local_stiffness_n_per_m"])
    rho = max(spectral_radius(build_model(offline, environment=env, coupled=[1]))
              for env in ("free", "contact"))
    assert rho > 1.0 and detail["spectral_radius"] == pytest.approx(rho, rel=1e-6)
    assert "user 1 coupled alone" in detail["configuration"]
    print(f"refused: spectral radius {detail['spectral_radius']:.4g} ({detail['configuration']}); "
          f"offline {rho:.4g}")
    assert mesh.fingerprints() == before


def test_a_good_change_is_applied_at_all_three_sites_at_one_tick(mesh):
    r = mesh.put(2, "/api/session/gains", {"site": 2, "peer": 3, "copy_damping_n_s_per_m": 0.9})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["broadcast"] is True and body["agreed_by"] == [1, 2, 3]
    tick, new = body["apply_tick"], body["fingerprint"]
    wait_until(lambda: set(mesh.fingerprints().values()) == {new}, 20.0, "the change everywhere")
    applied = {i: mesh.sites[i].get("/api/metrics")["session_changes"]["last_applied"]
               for i in IDS}
    assert {a["tick"] for a in applied.values()} == {tick}
    print(f"applied at tick {tick} at sites 1, 2, 3; late by "
          f"{', '.join(str(applied[i]['late_ms']) for i in IDS)} ms")
    assert {a["fingerprint"] for a in applied.values()} == {new}
    for i in IDS:                       # the gains used at site 2 for peer 3, nothing else
        live = parse_session(mesh.sites[i].get("/api/session")["session"])
        assert live.gains(2, 3).copy_damping_n_s_per_m == 0.9
        assert live.gains(3, 2) == SESSION.gains(3, 2) and live.site(1) == SESSION.site(1)
    assert all(mesh.connected(i, j) for i in IDS for j in IDS if i != j)


def test_a_change_while_a_link_is_down_is_refused_and_nothing_half_applied(mesh):
    sp = mesh.sites[1]
    os.killpg(sp.proc.pid, signal.SIGKILL)
    sp.proc.wait(10)
    wait_until(lambda: not mesh.connected(2, 1) and not mesh.connected(3, 1), 20.0,
               "sites 2 and 3 to see site 1 gone", poll_s=0.1)
    before = mesh.fingerprints((2, 3))
    r = mesh.put(2, "/api/session/gains", {"site": 2, "peer": 3, "copy_damping_n_s_per_m": 0.8})
    assert r.status_code == 503, r.text
    assert "site(s) 1 is down" in r.json()["detail"]["reason"]
    time.sleep(0.5)                  # a half-applied change would show on site 3 by now
    assert mesh.fingerprints((2, 3)) == before


async def _impostor(port: int, fingerprint: str, frames: list[dict], *, wait_for: str,
                    timeout_s: float = 120.0) -> dict | None:
    """Dial site 3 as site 1 with the token, send ``frames``, return the first frame of
    type ``wait_for`` from site 3 itself (then hang up)."""
    async with websockets.connect(f"ws://127.0.0.1:{port}/ws/peer", max_size=2**20) as ws:
        hello, _ = sign_hello(encode_hello(1, fingerprint, TOKEN, "three-user"),
                              link_secret(1, 3, TOKEN), 3)     # no site secrets: the token's
        await ws.send(hello)
        reply = json.loads(await ws.recv())
        assert reply["type"] == "accept", reply
        for f in frames:
            await ws.send(json.dumps(f))
        alive = asyncio.create_task(_keep_alive(ws))     # a silent link is closed after 5 s
        try:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                try:
                    data = await asyncio.wait_for(ws.recv(), deadline - time.monotonic())
                except (asyncio.TimeoutError, TimeoutError):
                    break
                if isinstance(data, str):
                    msg = json.loads(data)
                    if msg.get("type") == wait_for and msg.get("site") in (None, 3):
                        return msg
        finally:
            alive.cancel()
    return None


async def _keep_alive(ws: Any) -> None:
    """Well-formed packets of a resting site-1 hand, 20 a second."""
    seq = 0
    while True:
        seq += 1
        pkt = PeerPacket(site_id=1, seq=seq, send_time_s=0.0, hip_pos=(0.0, 0.1, 0.0),
                         hip_vel=(0.0, 0.0, 0.0), copy_pos=(0.0, 0.0, 0.0),
                         copy_vel=(0.0, 0.0, 0.0)).to_bytes()
        await ws.send(encode_packet_frame(seq, time.monotonic(), -1.0, 0.0, pkt))
        await asyncio.sleep(0.05)


def _proposal(session, base: str, pid: str) -> dict:
    return {"type": "propose", "id": pid, "origin": 1, "base": base,
            "fingerprint": session.fingerprint(), "session": session.to_dict(), "timeout_s": 20.0}


def test_an_unstable_gain_sent_over_ws_peer_is_refused(mesh):
    current = mesh.sites[3].get("/api/session")
    base = current["fingerprint"]
    running = parse_session(current["session"])
    bad = _with_local(running, 3, UNSTABLE_LOCAL["local_stiffness_n_per_m"])
    rejected = mesh.sites[3].get("/api/metrics")["rejected"].get("peer:session_refused", 0)
    vote = asyncio.run(_impostor(mesh.ports[3], base, [_proposal(bad, base, "1:evil:1")],
                                 wait_for="vote"))
    m = mesh.sites[3].get("/api/metrics")
    assert vote is not None, (m["rejected"], m["session_changes"])
    assert vote["site"] == 3 and vote["ok"] is False
    assert "spectral radius" in vote["reason"]
    # the old path: a plain announcement of the same session, applied by nobody
    announcement = {"type": "session", "id": "1:evil:2", "origin": 1,
                    "fingerprint": bad.fingerprint(), "session": bad.to_dict()}
    asyncio.run(_impostor(mesh.ports[3], base, [announcement], wait_for="never", timeout_s=1.0))
    wait_until(lambda: mesh.sites[3].get("/api/metrics")["rejected"].get(
        "peer:session_refused", 0) >= rejected + 2, 20.0, "both refusals counted")
    assert set(mesh.fingerprints((2, 3)).values()) == {base}


def test_a_proposer_that_goes_silent_mid_vote_changes_nothing(mesh):
    base = mesh.sites[3].get("/api/session")["fingerprint"]
    running = parse_session(mesh.sites[3].get("/api/session")["session"])
    good = running.with_scheme("predictive")
    # the impostor proposes, sees site 3's yes vote and hangs up before any commit
    vote = asyncio.run(_impostor(mesh.ports[3], base, [_proposal(good, base, "1:evil:3")],
                                 wait_for="vote"))
    assert vote is not None
    time.sleep(1.0)
    assert set(mesh.fingerprints((2, 3)).values()) == {base}
