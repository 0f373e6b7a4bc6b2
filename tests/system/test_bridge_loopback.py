"""Peer bridges in one process on loopback, over real websockets (uvicorn + FastAPI on the
accepting side, the ``websockets`` client on the dialing side), each driving a fake
runtime that steps a real :class:`SiteVE`. Checks the dialing rule, the handshake's
refusals, garbage handling, live session floods, reconnection and the delay-aware
horizon. Timing enters only as causality (a frame cannot arrive before its emulated
delay) and generous waits for things to happen."""

from __future__ import annotations

import asyncio
import collections
import json
import math
import socket
import struct
import time
from typing import Any, Awaitable, Callable

import pytest
import uvicorn
import websockets
from fastapi import FastAPI, WebSocket

from cohaptic.bridge import PeerBridge
from cohaptic.bridge.bridge import HORIZON_SLEW_S_PER_S
from cohaptic.bridge.emulation import MAX_TIMER_LEAD_S
from cohaptic.bridge.frames import encode_packet_frame
from cohaptic.bridge.handshake import encode_hello
from cohaptic.bridge.identity import sign_hello
from cohaptic.security.site_secrets import link_secret
from cohaptic.engine import load_session
from cohaptic.engine.packet import PeerPacket
from cohaptic.engine.environment import SiteVE

TOKEN = "loopback-token"
SESSION = load_session("three-user")


class FakeRuntime:
    """The slice of ``SiteRuntime`` the bridge uses, stepping a SiteVE in an asyncio task
    (the engine's time is ticks, so the asyncio pace does not change the physics)."""

    def __init__(self, session, site_id: int) -> None:
        self.session = session
        self.site_id = site_id
        self.ve = SiteVE(session, site_id, hip_pos=(0.0, 0.1, 0.0))
        self.rejected: collections.Counter = collections.Counter()
        self.inbox: list[bytes] = []
        self.delivered = 0
        self.horizons: dict[int, float] = {}
        self.applied: list[Any] = []
        self._handler: Callable[[int, bytes], None] | None = None
        self._task: asyncio.Task | None = None

    def set_outgoing_handler(self, handler):
        self._handler = handler

    def deliver_peer_packet(self, data: bytes) -> None:
        self.delivered += 1
        self.inbox.append(data)

    def reset_peer_order(self, peer_id: int) -> None:
        self.ve.reset_peer_order(peer_id)

    def set_prediction_horizon(self, peer_id: int, horizon_s: float) -> None:
        self.horizons[peer_id] = horizon_s
        self.ve.set_prediction_horizon(peer_id, horizon_s)

    def apply_session_change(self, new_session) -> None:
        self.session = new_session
        self.applied.append(new_session)

    async def _run(self) -> None:
        while True:
            for data in self.inbox:
                self.ve.receive(PeerPacket.from_bytes(data))
            self.inbox.clear()
            for dest, pkt in self.ve.step():
                if self._handler is not None:
                    self._handler(dest, pkt.to_bytes())
            await asyncio.sleep(0.001)

    def start(self) -> None:
        self._task = asyncio.create_task(self._run())

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)


def _listening_socket(port: int = 0) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind(("127.0.0.1", port))
    return s


class Site:
    """A fake runtime, its bridge, and a uvicorn server mounting ``/ws/peer``."""

    def __init__(self, site_id: int, ports: dict[int, int], *, session=SESSION,
                 emulate: bool = True, profile: str | None = None, token: str = TOKEN,
                 silent: bool = False) -> None:
        self.site_id = site_id
        self.silent = silent          # connected, but its loop sends nothing
        self.port = ports[site_id]
        self.runtime = FakeRuntime(session, site_id)
        peers = {j: f"ws://127.0.0.1:{p}" for j, p in ports.items() if j != site_id}
        self.bridge = PeerBridge(self.runtime, peers=peers, token=token,
                                 emulate_links=emulate, profile=profile, seed=site_id)
        app = FastAPI()

        @app.websocket("/ws/peer")
        async def peer(ws: WebSocket) -> None:
            await self.bridge.handle_incoming(ws)

        self.server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="off"))
        self._serve: asyncio.Task | None = None

    async def start(self) -> None:
        sock = _listening_socket(self.port)
        self._serve = asyncio.create_task(self.server.serve(sockets=[sock]))
        await until(lambda: self.server.started, 10.0)
        if not self.silent:
            self.runtime.start()
        await self.bridge.start()

    async def stop(self) -> None:
        await self.bridge.stop()
        await self.runtime.stop()
        self.server.should_exit = True
        if self._serve is not None:
            await asyncio.wait_for(self._serve, 10.0)

    def status(self, peer: int) -> dict[str, Any]:
        return next(p for p in self.bridge.peers_status() if p["site"] == peer)


def free_ports(n: int) -> list[int]:
    socks = [_listening_socket() for _ in range(n)]
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


async def until(cond: Callable[[], bool], timeout_s: float, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.02)


def run(coro_fn: Callable[[], Awaitable[None]]) -> None:
    asyncio.run(asyncio.wait_for(coro_fn(), 50.0))


async def mesh(**kw) -> dict[int, Site]:
    ports = dict(zip((1, 2, 3), free_ports(3)))
    sites = {i: Site(i, ports, **kw) for i in (1, 2, 3)}
    for s in sites.values():
        await s.start()
    return sites


def all_up(sites: dict[int, Site]) -> bool:
    return all(p["connected"] for s in sites.values() for p in s.bridge.peers_status())


# --------------------------------------------------------------------------- tests
def test_full_mesh_comes_up_measures_and_predicts():
    async def body() -> None:
        sites = await mesh()
        try:
            await until(lambda: all_up(sites), 15.0, "all six link ends")
            # one websocket per pair: 1 dials 2 and 3, 2 dials 3
            roles = {(i, p["site"]): p["role"] for i, s in sites.items()
                     for p in s.bridge.peers_status()}
            assert roles == {(1, 2): "dial", (1, 3): "dial", (2, 1): "accept", (2, 3): "dial",
                             (3, 1): "accept", (3, 2): "accept"}
            await until(lambda: all(s.runtime.horizons.keys() == set(SESSION.peers(i))
                                    for i, s in sites.items()), 20.0, "measured horizons")
            for i, s in sites.items():
                for j in SESSION.peers(i):
                    st = s.status(j)
                    emulated = SESSION.link(i, j).rtt_s * 1e3
                    assert st["emulated_rtt_ms"] == pytest.approx(emulated)
                    # causality: no echo comes back faster than the emulated delays, less
                    # the emulators' timer lead (at most MAX_TIMER_LEAD_S each way)
                    assert st["rtt_min_ms"] >= emulated - 2e3 * MAX_TIMER_LEAD_S - 0.05
                    assert st["rtt_ms"] < emulated + 1000.0
                    assert st["loss"] == 0.0 and st["rx_hz"] > 0.0
                    # the predictor horizon follows the measured one-way delay (eq 5.5,
                    # 9.2), which cannot be shorter than the emulated one by more than the
                    # emulators' timer lead
                    h = s.runtime.horizons[j]
                    assert h >= SESSION.one_way_delay_s(i, j) - MAX_TIMER_LEAD_S - 1e-4
                    assert s.runtime.ve.horizon_s[j] == h
                    assert s.runtime.ve.links[j].accepted > 0
                assert not s.runtime.rejected
        finally:
            for s in sites.values():
                await s.stop()

    run(body)


async def _raw_hello(port: int, **over) -> tuple[Any, dict]:
    ws = await websockets.connect(f"ws://127.0.0.1:{port}/ws/peer")
    msg = json.loads(encode_hello(1, SESSION.fingerprint(), TOKEN, "three-user"))
    msg.update(over)
    signed, _ = sign_hello(json.dumps(msg), link_secret(1, 2, TOKEN), 2)   # as site 1 would
    await ws.send(signed)
    reply = json.loads(await ws.recv())
    return ws, reply


async def _closed_code(ws) -> int:
    try:
        while True:
            await asyncio.wait_for(ws.recv(), 10.0)
    except websockets.ConnectionClosed as exc:
        return exc.rcvd.code if exc.rcvd else 1006


def test_refusals_wrong_token_fingerprint_and_dialing_rule():
    async def body() -> None:
        ports = dict(zip((1, 2, 3), free_ports(3)))
        site2 = Site(2, ports)
        await site2.start()
        try:
            for over, reason in [({"token": "nope"}, "token"),
                                 ({"session": "0123456789abcdef"}, "fingerprint"),
                                 ({"site": 3}, "dialing_rule"),
                                 ({"protocol": 99}, "protocol")]:
                ws, reply = await _raw_hello(ports[2], **over)
                assert reply["type"] == "refuse" and reply["reason"] == reason
                assert await _closed_code(ws) == 1008
                assert site2.runtime.rejected[f"peer:refused_{reason}"] == 1
            # no hello at all, just binary: refused as malformed
            ws = await websockets.connect(f"ws://127.0.0.1:{ports[2]}/ws/peer")
            await ws.send(b"\x00" * 212)
            assert json.loads(await ws.recv())["reason"] == "malformed"
            assert await _closed_code(ws) == 1008
            # a real site with other gains is refused by fingerprint and says why
            other = SESSION.with_scheme("predictive")
            site1 = Site(1, ports, session=other)
            await site1.start()
            await until(lambda: "fingerprint" in (site1.status(2)["last_error"] or ""), 10.0,
                        "the fingerprint refusal")
            assert not site1.status(2)["connected"]
            assert site1.runtime.rejected["peer:refused_fingerprint"] >= 1
            await site1.stop()
        finally:
            await site2.stop()

    run(body)


def _packet(site_id: int = 1, seq: int = 1) -> bytes:
    return PeerPacket(site_id=site_id, seq=seq, send_time_s=0.0, hip_pos=(0.0, 0.1, 0.0),
                      hip_vel=(0.0, 0.0, 0.0), copy_pos=(0.0, 0.0, 0.0),
                      copy_vel=(0.0, 0.0, 0.0)).to_bytes()


def _far_packet(seq: int) -> bytes:
    """A well-formed packet whose copy is a billion metres away (an impossible state)."""
    far = (1e9, 0.0, 0.0)
    return PeerPacket(site_id=1, seq=seq, send_time_s=0.0, hip_pos=far, hip_vel=(0.0, 0.0, 0.0),
                      copy_pos=far, copy_vel=(0.0, 0.0, 0.0)).to_bytes()


def test_garbage_is_counted_by_reason_then_closed_with_1008():
    async def body() -> None:
        ports = dict(zip((1, 2, 3), free_ports(3)))
        site2 = Site(2, ports, emulate=False)
        await site2.start()
        try:
            ws, reply = await _raw_hello(ports[2])
            assert reply["type"] == "accept" and reply["site"] == 2
            good = encode_packet_frame(1, time.monotonic(), -1.0, 0.0, _packet())
            await ws.send(good)
            await until(lambda: site2.runtime.delivered == 1, 10.0, "the good frame")
            nan_packet = bytearray(_packet(seq=2))
            nan_packet[-8:] = struct.pack("<d", math.nan)
            bad = [
                (good[:-3], "size"),
                (good + b"\x00" * 5000, "oversized"),
                (encode_packet_frame(2, math.inf, -1.0, 0.0, _packet(seq=2)), "non_finite"),
                (encode_packet_frame(3, 1.0, -1.0, 0.0, bytes(nan_packet)), "non_finite"),
                (encode_packet_frame(4, 1.0, -1.0, 0.0, _packet(site_id=3, seq=4)), "site"),
                (encode_packet_frame(5, 1.0, -1.0, 0.0, _far_packet(seq=5)), "range"),
                ('{"type": "shout"}', "control_type"),
                ("{not json", "malformed"),
            ]
            for frame, _ in bad:
                await ws.send(frame)
            want = collections.Counter(f"peer:{r}" for _, r in bad)
            await until(lambda: all(site2.runtime.rejected[k] >= n for k, n in want.items()),
                        10.0, "the rejections")
            assert site2.status(1)["connected"]          # a few bad frames: counted only
            assert site2.runtime.delivered == 1
            for _ in range(20):                          # garbage that keeps coming: closed
                await ws.send(b"garbage")
            assert await _closed_code(ws) == 1008
            await until(lambda: not site2.status(1)["connected"], 10.0, "the link to drop")
        finally:
            await site2.stop()

    run(body)


def test_session_change_floods_once_to_every_site():
    async def body() -> None:
        sites = await mesh(emulate=False)
        try:
            await until(lambda: all_up(sites), 15.0, "the mesh")
            new = SESSION.with_scheme("predictive")
            sites[3].runtime.apply_session_change(new)
            await sites[3].bridge.broadcast_session(new)
            await until(lambda: all(len(sites[i].runtime.applied) >= 1 for i in (1, 2)),
                        10.0, "the change on sites 1 and 2")
            await asyncio.sleep(0.3)                     # let any forwarded copies land
            for i in (1, 2):
                applied = sites[i].runtime.applied
                assert len(applied) == 1 and applied[0].fingerprint() == new.fingerprint()
                assert applied[0].scheme == "predictive"
            assert len(sites[3].runtime.applied) == 1    # its own, not an echo
            # links established before the change stay up; new handshakes use the new
            # fingerprint, which now agrees everywhere
            assert all_up(sites) and not any(s.runtime.rejected for s in sites.values())
        finally:
            for s in sites.values():
                await s.stop()

    run(body)


def test_a_restarted_peer_is_redialed():
    async def body() -> None:
        ports = dict(zip((1, 2, 3), free_ports(3)))
        site1, site2 = Site(1, ports, emulate=False), Site(2, ports, emulate=False)
        await site1.start()
        await site2.start()
        try:
            await until(lambda: site1.status(2)["connected"], 10.0, "the link")
            await site2.stop()
            await until(lambda: not site1.status(2)["connected"], 10.0, "the link to drop")
            site2 = Site(2, ports, emulate=False)
            await site2.start()
            await until(lambda: site1.status(2)["connected"] and site2.status(1)["connected"],
                        15.0, "the redial")
            assert site1.status(2)["connects"] == 2
            await until(lambda: site2.runtime.ve.links[1].accepted > 0, 10.0, "packets again")
        finally:
            await site1.stop()
            await site2.stop()

    run(body)


def test_horizon_slews_from_the_configured_delay_to_the_measured_one():
    """With the ``bristol`` profile (7.15 ms each way) the session still says 88 ms for the
    1-2 link: the horizon starts there and walks down, never by more than the slew limit
    per step, to the measured one-way delay, and never to zero on the way, even with a
    third peer connected that has sent nothing yet."""
    async def body() -> None:
        ports = dict(zip((1, 2, 3), free_ports(3)))
        sites = {i: Site(i, ports, profile="bristol", silent=(i == 3)) for i in (1, 2, 3)}
        for s in sites.values():
            await s.start()
        try:
            await until(lambda: sites[1].status(2)["connected"] and sites[1].status(3)["connected"],
                        10.0, "the links")
            seen: list[float] = []

            def converged() -> bool:
                st = sites[1].status(2)
                h = sites[1].runtime.horizons.get(2)
                if h is not None and (not seen or seen[-1] != h):
                    seen.append(h)
                med = st["rtt_median_ms"]
                return h is not None and med is not None and abs(h * 1e3 - med / 2) < 1.0

            await until(converged, 40.0, "the horizon to reach the measured delay")
            assert seen[0] <= 0.088 + 1e-9 and seen[0] > 0.08      # it starts at the session's
            assert min(seen) > 0.006                               # never collapses
            steps = [a - b for a, b in zip(seen, seen[1:])]
            assert max(steps) <= HORIZON_SLEW_S_PER_S * 0.2 + 1e-9  # slew limit, dt <= 0.2 s
            assert sites[1].runtime.ve.horizon_s[2] == seen[-1]
        finally:
            for s in sites.values():
                await s.stop()

    run(body)
