"""Three real ``cohaptic site`` processes (three-user session, ``--emulate-links``,
``--device sim``) on free loopback ports, driven only through HTTP and websockets.

The mesh starts once for the module and the tests run in file order, like a session of
use: links come up and measure the emulated round trips (176/80/112 ms, ±(10 % + 3 ms));
the loops run at 1 kHz; scheme and gains switch live on all sites (and back); bad peers
are refused; one site is killed (the other two keep serving and stay stable) and
restarted (it rejoins); finally, in the simulated users' ``hands-off`` phase, every copy
converges. The sim users' scenarios are phased by the wall clock (``cohaptic.site.loop.sim_user``),
so the hands-off window is known in advance.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import statistics
import time
from typing import Any, Callable

import pytest
import websockets

from cohaptic.engine import load_session
from cohaptic.engine.scenarios import DEFAULT_DURATION_S, SCENARIOS
from cohaptic.bridge.frames import encode_packet_frame
from cohaptic.engine.packet import PACKET_SIZE
from cohaptic.bridge.handshake import encode_hello
from cohaptic.bridge.identity import sign_hello
from cohaptic.security.site_secrets import link_secret
from site_helpers import TOKEN, SiteProcess, free_port, start_site, wait_healthy

pytestmark = pytest.mark.timeout(240)

# These tests measure real-time behaviour (1 kHz loops, RTTs within 3 ms, copies that stay
# coupled). On an oversubscribed machine none of that holds: at a load average of 12-19 on
# 2 cores the bridges and loops of three sites fall hundreds of ms behind, the effective
# delays far exceed the ones the three-user gains were designed for, and the copies
# diverge (observed). They are skipped, saying so, beyond this many runnable tasks per core.
MAX_LOAD_PER_CORE = 3.0

SESSION = load_session("three-user")
IDS = (1, 2, 3)
RTT_MS = {frozenset((1, 2)): 176.0, frozenset((1, 3)): 80.0, frozenset((2, 3)): 112.0}
CYCLE_S = sum(DEFAULT_DURATION_S[s] for s in SCENARIOS)
HANDS_OFF_START_S = sum(DEFAULT_DURATION_S[s] for s in SCENARIOS[:SCENARIOS.index("hands-off")])
CONVERGED_M = 0.5e-3


def poll(fn: Callable[[], Any], timeout_s: float, what: str, every_s: float = 0.2) -> Any:
    deadline = time.monotonic() + timeout_s
    last: Any = None
    while time.monotonic() < deadline:
        try:
            last = fn()
            if last:
                return last
        except Exception as exc:   # a site still starting or just killed
            last = exc
        time.sleep(every_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what} (last: {last!r})")


class Mesh:
    def __init__(self, tmp_path) -> None:
        self.tmp_path = tmp_path
        self.ports = {i: free_port() for i in IDS}
        self.sites: dict[int, SiteProcess] = {}

    def peers_of(self, i: int) -> dict[int, str]:
        return {j: f"ws://127.0.0.1:{self.ports[j]}" for j in IDS if j != i}

    def start(self, i: int, wait: bool = True) -> SiteProcess:
        sp = start_site(self.tmp_path, session="three-user", site=i, device="sim",
                        api_port=self.ports[i], peers=self.peers_of(i),
                        extra_args=["--emulate-links"], wait=wait)
        self.sites[i] = sp
        return sp

    def kill(self, i: int) -> None:
        sp = self.sites[i]
        os.killpg(sp.proc.pid, signal.SIGKILL)      # the site and its loop process: a crash
        sp.proc.wait(10)
        sp.client.close()

    def peers(self, i: int) -> dict[int, dict]:
        return {p["site"]: p for p in self.sites[i].get("/api/peers")}

    def all_connected(self, ids=IDS) -> bool:
        return all(self.peers(i)[j]["connected"] for i in ids for j in ids if j != i)


@pytest.fixture(scope="module")
def mesh(tmp_path_factory):
    load, cores = os.getloadavg()[0], os.cpu_count() or 1
    if load > MAX_LOAD_PER_CORE * cores:
        pytest.skip(f"load average {load:.1f} on {cores} cores: too busy to keep real time "
                    f"(limit {MAX_LOAD_PER_CORE:g} per core)")
    m = Mesh(tmp_path_factory.mktemp("mesh"))
    try:
        for i in IDS:
            m.start(i, wait=False)
        for sp in m.sites.values():
            wait_healthy(sp)
        # each site imports the analysis at start, in the background; let it finish first
        poll(lambda: all("analysis ready" in sp.log() for sp in m.sites.values()), 60.0,
             "every site's analysis import")
        poll(m.all_connected, 30.0, "all six link ends")
        yield m
    finally:
        for sp in m.sites.values():
            sp.stop()


def test_links_measure_the_emulated_round_trips(mesh):
    """Each link's median RTT over a second of packets matches the emulated round trip
    within ±(10 % + 3 ms). A shared machine has load spikes, so each link gets up to
    20 s to show it (one good second per link), not one snapshot."""
    ok: dict[tuple[int, int], dict] = {}
    last: dict[tuple[int, int], dict] = {}
    deadline = time.monotonic() + 20.0
    while len(ok) < 6 and time.monotonic() < deadline:
        for row in _rtt_rows(mesh):
            key = (row["i"], row["j"])
            last[key] = row
            emulated = RTT_MS[frozenset(key)]
            if (row["rtt_samples_ok"] and row["emulated_rtt_ms"] == pytest.approx(emulated)
                    and abs(row["rtt_median_ms"] - emulated) <= 0.10 * emulated + 3.0):
                ok.setdefault(key, row)
        time.sleep(0.5)
    missing = {k: (last[k]["rtt_median_ms"], RTT_MS[frozenset(k)]) for k in last if k not in ok}
    assert not missing, f"median RTT vs emulated (ms) off by more than 10 % + 3 ms: {missing}"
    for (i, j), row in ok.items():
        # the predictor's horizon walks (slew-limited) from the configured one-way delay
        # toward half the link's low RTT percentile, and never beyond the measured delay
        configured, low = RTT_MS[frozenset((i, j))] / 2.0, row["rtt_low_ms"] / 2.0
        tol = 0.10 * configured + 3.0
        brief = {k: row[k] for k in ("i", "j", "horizon_ms", "horizon_measured", "rtt_low_ms",
                                     "rtt_median_ms", "rtt_min_ms", "received", "connects")}
        assert row["horizon_measured"], brief
        assert min(configured, low) - tol <= row["horizon_ms"] <= max(configured, low) + tol, brief
        assert row["loss"] == 0.0 and row["rx_hz"] > 60.0


def _rtt_rows(mesh) -> list[dict]:
    rows = []
    for i in IDS:
        for j, p in mesh.peers(i).items():
            rows.append(dict(p, i=i, j=j, rtt_samples_ok=p["received"] >= 125
                             and p["rtt_median_ms"] is not None and p["horizon_measured"]))
    return rows


def test_loops_run_at_1_khz(mesh):
    """The loops' own rate (ticks over their last second), polled for 5 s: its median is
    the rate; a shared machine's stalls show as dips, which the tick count bounds."""
    first = {i: (time.monotonic(), mesh.sites[i].get("/api/metrics")["loop"]["ticks"]) for i in IDS}
    rates: dict[int, list[float]] = {i: [] for i in IDS}
    for _ in range(10):
        for i in IDS:
            rates[i].append(mesh.sites[i].get("/api/metrics")["loop"]["rate_hz"])
        time.sleep(0.5)
    for i in IDS:
        t0, k0 = first[i]
        k1 = mesh.sites[i].get("/api/metrics")["loop"]["ticks"]
        by_ticks = (k1 - k0) / (time.monotonic() - t0)
        assert statistics.median(rates[i]) >= 990.0, f"site {i}: {rates[i]}"
        assert by_ticks >= 900.0, f"site {i}: {by_ticks:.1f} Hz over the window"


def _sessions(mesh) -> dict[int, dict]:
    return {i: mesh.sites[i].get("/api/session") for i in IDS}


def _put(mesh, i: int, path: str, body: dict):
    # the stability analysis behind a change can take seconds on a loaded machine
    return mesh.sites[i].client.put(path, json=body, timeout=60.0,
                                    headers=mesh.sites[i].auth())


def test_scheme_and_gains_switch_live_on_all_sites(mesh):
    original = SESSION.fingerprint()
    assert {d["fingerprint"] for d in _sessions(mesh).values()} == {original}
    r = _put(mesh, 1, "/api/session/scheme", {"scheme": "predictive"})
    assert r.status_code == 200, r.text
    poll(lambda: all(d["session"]["scheme"] == "predictive" for d in _sessions(mesh).values()),
         10.0, "the scheme on all sites")
    r = _put(mesh, 2, "/api/session/gains", {"site": 2, "peer": 3, "copy_damping_n_s_per_m": 0.9})
    assert r.status_code == 200, r.text
    changed = r.json()["fingerprint"]
    poll(lambda: {d["fingerprint"] for d in _sessions(mesh).values()} == {changed}, 10.0,
         "the gains on all sites")
    # and back, so that a restarted site (which loads the preset) agrees again
    assert _put(mesh, 3, "/api/session/gains", {"site": 2, "peer": 3,
                                               "copy_damping_n_s_per_m": 0.7}).status_code == 200
    assert _put(mesh, 3, "/api/session/scheme", {"scheme": "ff-predictive"}).status_code == 200
    poll(lambda: {d["fingerprint"] for d in _sessions(mesh).values()} == {original}, 10.0,
         "the original session everywhere")
    assert mesh.all_connected()


async def _try_peer(port: int, hello: dict, frames: list[bytes]) -> tuple[dict, int]:
    async with websockets.connect(f"ws://127.0.0.1:{port}/ws/peer") as ws:
        await ws.send(json.dumps(hello))
        reply = json.loads(await ws.recv())
        try:
            for f in frames:                  # a refused one is closed under them
                await ws.send(f)
        except websockets.ConnectionClosed as exc:
            return reply, exc.rcvd.code if exc.rcvd else 1006
        try:
            while True:
                await asyncio.wait_for(ws.recv(), 10.0)
        except websockets.ConnectionClosed as exc:
            return reply, exc.rcvd.code if exc.rcvd else 1006


def test_wrong_token_fingerprint_and_garbage_are_refused(mesh):
    port = mesh.ports[3]
    good = json.loads(encode_hello(1, SESSION.fingerprint(), TOKEN, "three-user"))
    before = mesh.sites[3].get("/api/metrics")["rejected"]
    reply, code = asyncio.run(_try_peer(port, dict(good, token="not-the-token"), []))
    assert reply == {"type": "refuse", "reason": "token", "detail": "wrong session token"}
    assert code == 1008
    other = SESSION.with_scheme("distributed").fingerprint()
    reply, code = asyncio.run(_try_peer(port, dict(good, session=other), []))
    assert reply["reason"] == "fingerprint" and other in reply["detail"] and code == 1008
    # an impostor with the token claiming site 1, to send garbage: its hello unsigned is
    # refused (identity); signed with the key any token holder can make, it is refused as
    # a duplicate of the live site 1; no frame of it is read (garbage on a link:
    # test_bridge_loopback.py)
    poll(mesh.all_connected, 20.0, "the mesh before the impostor")
    garbage = [b"\x01" * 10] * 6 + [encode_packet_frame(1, 1.0, -1.0, 0.0, b"\x00" * PACKET_SIZE)] * 6
    reply, code = asyncio.run(_try_peer(port, good, garbage))
    assert reply["reason"] == "identity" and code == 1008
    signed = json.loads(sign_hello(json.dumps(good), link_secret(1, 3, TOKEN), 3)[0])
    reply, code = asyncio.run(_try_peer(port, signed, garbage))
    assert reply["reason"] == "duplicate" and code == 1008
    after = mesh.sites[3].get("/api/metrics")["rejected"]
    gained = {k: after.get(k, 0) - before.get(k, 0) for k in after}
    assert gained["peer:refused_token"] == 1 and gained["peer:refused_fingerprint"] == 1
    assert gained["peer:refused_identity"] == 1 and gained["peer:refused_duplicate"] == 1
    assert gained.get("peer:size", 0) == 0 and gained.get("peer:magic", 0) == 0
    poll(mesh.all_connected, 20.0, "the mesh after the impostor")
    assert mesh.sites[3].get("/api/health")["status"] == "ok"


def _discrepancy_m(mesh, i: int, peers) -> dict[int, float]:
    d = mesh.sites[i].get("/api/metrics")["sync"]["copy_discrepancy_m"]
    return {int(k): v for k, v in d.items() if int(k) in peers}


def test_killed_site_others_stay_stable_then_it_rejoins(mesh):
    mesh.kill(3)
    poll(lambda: not any(mesh.peers(i)[3]["connected"] for i in (1, 2)), 10.0,
         "sites 1 and 2 to see site 3 gone")
    worst = 0.0
    for _ in range(10):                        # two seconds with site 3 dead
        for i in (1, 2):
            assert mesh.sites[i].get("/api/health")["status"] == "ok"
            worst = max(worst, *_discrepancy_m(mesh, i, {1, 2}).values())
            state = mesh.sites[i].get("/api/state")
            assert all(abs(c) < 0.5 for c in state["box_pos"]), state["box_pos"]
        time.sleep(0.2)
    assert worst < 0.05, f"copies 1 and 2 drifted {worst * 1e3:.1f} mm apart"
    poll(lambda: all(p["site_id"] != 3 or p["weight"] == 0.0 for p in
                     mesh.sites[1].get("/api/state")["peers"]), 10.0, "site 3's couplers faded out")
    assert mesh.peers(1)[2]["connected"]
    mesh.start(3)
    poll(mesh.all_connected, 30.0, "site 3 to rejoin")
    assert mesh.peers(1)[3]["connects"] >= 2


def _converged(mesh) -> bool:
    for i in IDS:
        d = _discrepancy_m(mesh, i, set(IDS))
        if set(d) != set(IDS) - {i} or max(d.values()) >= CONVERGED_M:
            return False
    boxes = [mesh.sites[i].get("/api/state")["box_pos"] for i in IDS]
    return all(max(abs(x - y) for x, y in zip(b, boxes[0])) < CONVERGED_M for b in boxes[1:])


def test_copies_converge_in_hands_off(mesh):
    """In the users' hands-off phase (wall-clock phased) every copy, including the
    restarted site's, comes within 0.5 mm of every other: checked from 2 s into the
    phase to its end, in this cycle or, if site 3 rejoined too late for it, the next."""
    def phase() -> float:
        return time.time() % CYCLE_S

    deadline = time.monotonic() + 2 * CYCLE_S
    seen: list[float] = []
    while time.monotonic() < deadline:
        p = phase()
        if HANDS_OFF_START_S + 2.0 <= p < CYCLE_S - 0.3:
            if _converged(mesh):
                return
            seen.append(max(max(_discrepancy_m(mesh, i, set(IDS)).values()) for i in IDS))
            time.sleep(0.25)
        else:
            time.sleep(min(1.0, max(0.05, (HANDS_OFF_START_S + 2.0 - p) % CYCLE_S)))
    raise AssertionError(f"no convergence in hands-off; worst discrepancies seen (m): {seen[-8:]}")
