"""Hostile and unlucky input at a real site's edges, as the user feels it: a teleporting
device, a device flooding samples, integers of hundreds of digits, half-open HTTP
connections, and oversized bodies sent without a token.

Each test starts real ``cohaptic site`` processes on free loopback ports and talks to them
over real sockets. Bounds are generous (the machine is shared) but each one fails on the
behaviour measured before the fix.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
import time

import pytest
import websockets

from cohaptic.devices.ws_protocol import encode_hello
from cohaptic.engine import load_session
from cohaptic.engine.limits import limits_for
from cohaptic.site.api.http_limits import HEAD_TIMEOUT_S, MAX_PER_SOURCE
from site_helpers import TOKEN, free_port, site_process, start_site, wait_until

pytestmark = pytest.mark.timeout(240)

SESSION = "two-user-prediction"
STRANGER = "127.0.0.2"          # another loopback address than the site's own clients
WORKSPACE = ((-0.3, -0.3, -0.3), (0.3, 0.3, 0.3))


def _hello(rate_hz: float = 1000.0) -> str:
    return encode_hello(token=TOKEN, name="test", dof=3, workspace_m=WORKSPACE, max_force_n=10.0,
                        rate_hz=rate_hz)


async def _device(url: str, samples, duration_s: float, rate_hz: float) -> dict:
    """Send ``samples(k)`` (a JSON text) at ``rate_hz`` for ``duration_s``; count forces.
    The frames are encoded before the clock starts, so the sender costs this process as
    little as it can (it shares it with the force reader)."""
    texts = [samples(k) for k in range(int(duration_s * rate_hz) + 1)]
    forces = 0
    async with websockets.connect(url, compression=None, max_queue=None) as ws:
        await ws.send(_hello(min(rate_hz, 20000.0)))
        welcome = json.loads(await ws.recv())
        assert welcome["type"] == "welcome"

        async def reader() -> None:
            nonlocal forces
            with contextlib.suppress(websockets.ConnectionClosed):
                async for msg in ws:
                    if '"force"' in msg:
                        forces += 1

        task = asyncio.get_running_loop().create_task(reader())
        t0 = time.monotonic()
        k = 0
        with contextlib.suppress(websockets.ConnectionClosed):
            while (now := time.monotonic()) - t0 < duration_s:
                due = int((now - t0) * rate_hz)
                while k < min(due, len(texts)):
                    await ws.send(texts[k])
                    k += 1
                await asyncio.sleep(0.001)
        elapsed = time.monotonic() - t0
        before = forces
        await asyncio.sleep(0.2)
        task.cancel()
        return {"sent": k, "forces_per_s": before / elapsed, "close_code": ws.close_code}


def _sample(k: int, x: float, t_s: float | None = None) -> str:
    return json.dumps({"type": "sample", "seq": k, "t_s": k * 1e-3 if t_s is None else t_s,
                       "position_m": [x, 0.05, 0.0]})


def _rejected(sp) -> dict:
    return sp.get("/api/metrics")["rejected"]


def test_a_teleporting_device_is_refused_and_the_mesh_stays_together(tmp_path):
    """Defect 4: 1 m jumps every sample at 1 kHz (inside the old 10 m bound) threw the box
    3-6.5 m away and split the mesh for good. Now the jumps are refused (``device:jump``),
    both boxes stay in the workspace and the link is engaged afterwards."""
    p2 = free_port()
    s2 = start_site(tmp_path, session=SESSION, site=2, device="sim", api_port=p2,
                    extra_args=["--emulate-links"])
    s1 = start_site(tmp_path, session=SESSION, site=1, device="ws",
                    peers={2: f"ws://127.0.0.1:{p2}"}, extra_args=["--emulate-links"])
    try:
        wait_until(lambda: s1.get("/api/state")["peers"][0]["weight"] == 1.0, 40, "link up")
        out = asyncio.run(_device(s1.ws_url("/ws/device"),
                                  lambda k: _sample(k, 0.25 if k % 2 else -0.25), 3.0, 1000.0))
        print(f"teleporting device: {out}, rejected at site 1: {_rejected(s1)}")
        # every sample that would move the hand 0.5 m in a millisecond is refused; the ones
        # at the last accepted place pass (they move nothing); 200 bad frames cut it off
        assert _rejected(s1).get("device:jump", 0) >= 100
        lim = limits_for(load_session(SESSION))
        for sp in (s1, s2):
            box = sp.get("/api/state")["box_pos"]
            assert all(lo <= c <= hi for c, lo, hi in zip(box, lim.workspace_min_m, lim.workspace_max_m))
        wait_until(lambda: s1.get("/api/state")["peers"][0]["weight"] == 1.0
                   and s2.get("/api/state")["peers"][0]["weight"] == 1.0, 10, "mesh re-engaged")
    finally:
        s1.stop()
        s2.stop()


def test_a_flooding_device_keeps_the_force_stream_at_the_loop_rate(tmp_path):
    """Defect 5: a client sending ~4.5k samples/s dropped the force stream from 1000/s to
    11-443/s. Samples are now coalesced before the loop (counted), and the forces keep
    the rate a 1 kHz client gets in the same run."""
    load, cores = os.getloadavg()[0], os.cpu_count() or 1
    if load > 6.0 * cores:
        pytest.skip(f"load average {load:.1f} on {cores} cores: the test client itself cannot "
                    "keep a 5 kHz sender and a 1 kHz reader going")
    with site_process(tmp_path, session=SESSION, site=1, device="ws") as sp:
        url = sp.ws_url("/ws/device")
        calm = asyncio.run(_device(url, lambda k: _sample(k, 0.01 * (k % 100) / 100), 3.0, 1000.0))
        flood = asyncio.run(_device(url, lambda k: _sample(k, 0.01 * (k % 100) / 100, k * 2e-4),
                                    3.0, 5000.0))
        print(f"forces/s: calm {calm['forces_per_s']:.0f}, flood {flood['forces_per_s']:.0f} "
              f"({flood['sent'] / 3:.0f} samples/s); rejected {_rejected(sp)}")
        assert flood["sent"] > 3 * calm["sent"]
        assert _rejected(sp).get("device:coalesced", 0) > flood["sent"] // 2
        # before: 11-443 forces/s against 1000 (a ratio under 0.45); the sender shares
        # this process with the reader, so the ratio is what is compared
        assert flood["forces_per_s"] > 0.6 * calm["forces_per_s"] > 250
        assert sp.get("/api/metrics")["loop"]["rate_hz"] > 900


def test_integers_of_hundreds_of_digits_are_refused_and_counted(tmp_path):
    """Defect 6: a 401-digit integer made ``PUT /api/session/gains`` answer 500 and
    ``/ws/device`` close with 1006 after a traceback."""
    huge = int("9" * 401)
    with site_process(tmp_path, session=SESSION, site=1, device="ws") as sp:
        r = sp.put("/api/session/gains", {"site": 1, "peer": 2, "copy_stiffness_n_per_m": huge})
        assert r.status_code == 422 and "copy_stiffness_n_per_m" in r.text

        async def device() -> bool:
            async with websockets.connect(sp.ws_url("/ws/device")) as ws:
                await ws.send(_hello())
                await ws.recv()
                await ws.send(json.dumps({"type": "sample", "seq": huge, "t_s": 0.0,
                                          "position_m": [0.0, 0.05, 0.0]}))
                await ws.send(json.dumps({"type": "sample", "seq": 1, "t_s": 0.0,
                                          "position_m": [huge, 0.05, 0.0]}))
                await asyncio.sleep(0.05)
                await ws.send(_sample(2, 0.0))
                await asyncio.sleep(0.3)
                return ws.close_code is None
        assert asyncio.run(device())                   # still open: rejected, not crashed
        rej = _rejected(sp)
        assert rej.get("device:range", 0) >= 2 and rej.get("api:huge_number", 0) == 1
        assert "Traceback" not in sp.log()


def _raw(port: int, head: bytes, timeout_s: float = 5.0) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as s:
        s.sendall(head)
        return s.recv(4096)


def test_a_large_body_is_refused_before_it_is_read_and_without_a_token_first(tmp_path):
    """Defect 7: a 10 MB body was read in full before the token check. The answer now
    comes from the head alone: 401 without the token, 413 with it; no body byte sent."""
    with site_process(tmp_path, session=SESSION, site=1, device="ws") as sp:
        head = (b"PUT /api/session/gains HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                b"Content-Length: 10000000\r\n")
        assert _raw(sp.api_port, head + b"\r\n").startswith(b"HTTP/1.1 401")
        auth = f"Authorization: Bearer {TOKEN}\r\n".encode()
        assert _raw(sp.api_port, head + auth + b"\r\n").startswith(b"HTTP/1.1 413")
        rej = _rejected(sp)
        assert rej["api:token"] == 1 and rej["http:body_size"] == 1
        doc = sp.get("/api/session")                   # public by decision: no secret in it
        assert TOKEN not in json.dumps(doc)


def _hung_up(s: socket.socket) -> bool:
    """The server closed this connection (EOF, or a reset for the unread head)."""
    try:
        return s.recv(16) == b""
    except ConnectionResetError:
        return True


def test_half_open_connections_are_closed_and_the_api_keeps_answering(tmp_path):
    """Defect 7: 500 half-open connections stayed open indefinitely. Now a connection
    whose request head does not arrive in time is closed (counted) and the API answers
    throughout."""
    with site_process(tmp_path, session=SESSION, site=1, device="ws") as sp:
        socks = []
        for k in range(300):                  # from another address than the probes
            s = socket.create_connection(("127.0.0.1", sp.api_port), timeout=HEAD_TIMEOUT_S + 10,
                                         source_address=(STRANGER, 0))
            if k % 2:
                s.sendall(b"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\n")   # a head that never ends
            socks.append(s)
        assert sp.get("/api/health")["status"] == "ok"
        t0 = time.monotonic()
        closed = sum(1 for s in socks if _hung_up(s))
        waited = time.monotonic() - t0
        for s in socks:
            s.close()
        # the client's kept-alive connection idled as long as the head timeout, which is
        # also the server's keep-alive: a request on it now races its close; a fresh one
        import httpx
        sp.client.close()
        sp.client = httpx.Client(base_url=sp.base_url, timeout=30.0)
        print(f"{closed} of {len(socks)} half-open connections closed after {waited:.1f} s")
        assert closed == len(socks) and waited < HEAD_TIMEOUT_S + 8
        rej = _rejected(sp)
        assert rej.get("http:head_timeout", 0) + rej.get("http:source_half_open", 0) >= 300
        assert sp.get("/api/health")["status"] == "ok"


def test_oversized_websocket_frames_are_counted(tmp_path):
    """Defect 7: frames over the 64 KiB limit were closed with 1009 but not counted."""
    with site_process(tmp_path, session=SESSION, site=1, device="ws") as sp:

        async def send_big(path: str, hello: str | None) -> int | None:
            async with websockets.connect(sp.ws_url(path), max_size=None) as ws:
                if hello is not None:
                    await ws.send(hello)
                    await ws.recv()
                await ws.send("x" * (128 * 1024))
                with contextlib.suppress(websockets.ConnectionClosed):
                    await asyncio.wait_for(ws.recv(), 10)
                return ws.close_code

        assert asyncio.run(send_big("/ws/peer", None)) == 1009
        assert asyncio.run(send_big("/ws/device", _hello())) == 1009
        wait_until(lambda: _rejected(sp).get("peer:oversized", 0) == 1
                   and _rejected(sp).get("device:oversized", 0) == 1, 10, "both counted")


# --------------------------------------------------------------------------- who a site is
def _peer_view(sp, j: int) -> dict:
    return next(p for p in sp.get("/api/peers") if p["site"] == j)


def _heard(sp, j: int) -> bool:
    """Site ``sp`` takes site ``j``'s packets now (its loop's newest is young)."""
    p = next(p for p in sp.get("/api/state")["peers"] if p["site_id"] == j)
    return 0.0 <= p["age_s"] < 0.5


def _keys(tmp_path) -> tuple[str, dict[int, str]]:
    """``cohaptic tokens --sites 2``: the token and each site's --site-secrets file."""
    import subprocess
    import sys

    out = tmp_path / "keys"
    subprocess.run([sys.executable, "-m", "cohaptic.cli", "tokens", "--sites", "2", "--out",
                    str(out)], check=True, capture_output=True, timeout=60)
    return (out / "token").read_text().strip(), {i: str(out / f"site{i}.secrets") for i in (1, 2)}


async def _claim_site_1(port: int, fingerprint: str, token: str, key: bytes, epoch: int) -> dict:
    """A hello as site 1 signed with ``key``; the acceptor's answer."""
    from cohaptic.bridge.handshake import encode_hello as peer_hello
    from cohaptic.bridge.identity import sign_hello

    async with websockets.connect(f"ws://127.0.0.1:{port}/ws/peer") as ws:
        text, _ = sign_hello(peer_hello(1, fingerprint, token, SESSION, epoch), key, 2)
        await ws.send(text)
        return json.loads(await asyncio.wait_for(ws.recv(), 10))


def test_an_impostor_with_the_token_but_not_site_1s_secret_is_refused(tmp_path):
    """Defect: a token holder dialing as site 1 held site 1's link 99.5 % of 10 s. With
    ``--site-secrets`` the real site 1 (its pair key) is linked, and a process with the
    token that signs its hello with the only key it can make is refused (``identity``)
    every time, the real link never replaced."""
    from cohaptic.security.site_secrets import link_secret

    token, files = _keys(tmp_path)
    p2 = free_port()
    started = []
    try:
        s2 = start_site(tmp_path, session=SESSION, site=2, device="sim", api_port=p2,
                        token=token, extra_args=["--site-secrets", files[2]])
        started.append(s2)
        started.append(start_site(tmp_path, session=SESSION, site=1, device="sim", token=token,
                                  peers={2: f"ws://127.0.0.1:{p2}"},
                                  extra_args=["--site-secrets", files[1]]))
        wait_until(lambda: _heard(s2, 1), 40, "the real site 1 heard (its key is taken)")
        fp = s2.get("/api/session")["fingerprint"]

        async def attack() -> list[dict]:
            return [await _claim_site_1(p2, fp, token, link_secret(1, 2, token), 7 + k)
                    for k in range(20)]

        answers = asyncio.run(attack())
        print(f"impostor answers: {[a.get('reason') for a in answers][:3]}...; "
              f"site 2 rejected {_rejected(s2)}")
        assert all(a["type"] == "refuse" and a["reason"] == "identity" for a in answers)
        assert _rejected(s2).get("peer:refused_identity", 0) == 20
        assert _peer_view(s2, 1)["connects"] == 1
        wait_until(lambda: _heard(s2, 1), 20, "the real site 1 still heard")
    finally:
        for sp in reversed(started):
            sp.stop()


def test_a_second_process_as_site_1_is_refused_once_and_the_link_stays(tmp_path):
    """Defect: two processes configured as site 1 took the link from each other 97 times
    per link in 20 s (199 log lines), never detected. The newer one is now refused as a
    ``duplicate``, told so in one line, and retries rarely; the first keeps its link."""
    p2 = free_port()
    started = []
    try:
        s2 = start_site(tmp_path, session=SESSION, site=2, device="sim", api_port=p2)
        started.append(s2)
        started.append(start_site(tmp_path, session=SESSION, site=1, device="sim",
                                  peers={2: f"ws://127.0.0.1:{p2}"}))
        wait_until(lambda: _heard(s2, 1), 40, "the first site 1 heard")
        second = start_site(tmp_path, session=SESSION, site=1, device="sim",
                            peers={2: f"ws://127.0.0.1:{p2}"})
        started.append(second)
        wait_until(lambda: "duplicate" in (_peer_view(second, 2)["last_error"] or ""), 30,
                   "the second site 1 told it is a duplicate")
        t0 = time.monotonic()
        while time.monotonic() - t0 < 8.0:                 # the link holds throughout
            assert _peer_view(s2, 1)["connects"] == 1
            time.sleep(0.5)
        told = second.log().count("refused this process")
        refused = _rejected(s2).get("peer:refused_duplicate", 0)
        print(f"second site 1: told {told} time(s); site 2 refused it {refused} time(s) "
              f"in ~10 s; link connects {_peer_view(s2, 1)['connects']}")
        assert told == 1 and 1 <= refused <= 3
        assert not _peer_view(second, 2)["connected"]
        wait_until(lambda: _heard(s2, 1), 20, "the first site 1 still heard")
    finally:
        for sp in reversed(started):
            sp.stop()


def test_a_forged_sequence_number_does_not_poison_the_loss(tmp_path):
    """Defect: one frame numbered 2**31 made ``/api/peers`` report ~100 % loss for the rest
    of the connection. Well-formed frames count; the forged one is refused (``peer:seq``)
    and the loss stays 0."""
    from cohaptic.bridge.frames import encode_packet_frame
    from cohaptic.bridge.handshake import encode_hello as peer_hello
    from cohaptic.bridge.identity import sign_hello
    from cohaptic.engine.packet import PeerPacket
    from cohaptic.security.site_secrets import link_secret

    with site_process(tmp_path, session=SESSION, site=2, device="sim") as s2:
        fp = s2.get("/api/session")["fingerprint"]

        def frame(seq: int) -> bytes:
            pkt = PeerPacket(1, seq, seq * 1e-3, (0.0, 0.05, 0.0), (0.0, 0.0, 0.0),
                             (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
            return encode_packet_frame(seq, time.monotonic(), -1.0, 0.0, pkt.to_bytes(), 99)

        async def peer() -> None:
            async with websockets.connect(s2.ws_url("/ws/peer")) as ws:
                text, _ = sign_hello(peer_hello(1, fp, TOKEN, SESSION, 99),
                                     link_secret(1, 2, TOKEN), 2)
                await ws.send(text)
                assert json.loads(await ws.recv())["type"] == "accept"
                for seq in [*range(1, 51), 2**31, *range(51, 101)]:
                    await ws.send(frame(seq))
                    await asyncio.sleep(0.002)
                deadline = time.monotonic() + 20.0
                while (view := _peer_view(s2, 1))["received"] < 100 \
                        and time.monotonic() < deadline:
                    await asyncio.sleep(0.1)
                print(f"after a forged number: loss {view['loss']}, received "
                      f"{view['received']}, rejected {view['rejected']}")
                assert view["received"] == 100 and view["loss"] == 0.0
                assert view["rejected"] == {"seq": 1}

        asyncio.run(peer())


# --------------------------------------------------------------------------- what a stranger holds
_UPGRADE = (b"GET /ws/peer HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
            b"Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
            b"Sec-WebSocket-Version: 13\r\n\r\n")


def _fd_budget(want: int) -> int:
    """Raise this process's open-file limit toward ``want`` + headroom; what it allows."""
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    target = want + 256 if hard == resource.RLIM_INFINITY else min(hard, want + 256)
    if soft < target:
        resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
    return max(0, resource.getrlimit(resource.RLIMIT_NOFILE)[0] - 256)


class Stranger:
    """From 127.0.0.2, over and over: ``n_ws`` websocket upgrades that never say hello and
    ``n_half`` connections whose request head never ends, all held for ``hold_s`` and
    then opened again (what the site closed comes back; closed with RST, so no TIME_WAIT
    piles up). A hold, not a connection-rate flood: a flood faster than the loaded
    site's event loop accepts fills the kernel's accept queue, which no per-source rule
    in the process can see (docs/reliability.md, Limits)."""

    def __init__(self, port: int, n_ws: int, n_half: int, hold_s: float = 10.0) -> None:
        import threading

        self.port, self.n_ws, self.n_half, self.hold_s = port, n_ws, n_half, hold_s
        self.rounds = self.opened = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _open(self, head: bytes) -> socket.socket | None:
        import struct

        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        try:
            s.bind((STRANGER, 0))
            s.settimeout(1.0)
            s.connect(("127.0.0.1", self.port))
            s.sendall(head)
            self.opened += 1
            return s
        except OSError:
            s.close()
            return None

    def _run(self) -> None:
        held: list[socket.socket] = []
        while not self.stop.is_set():
            fresh = [self._open(_UPGRADE) for _ in range(self.n_ws)]
            fresh += [self._open(b"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\n")
                      for _ in range(self.n_half)]
            for s in held:
                s.close()
            held = [s for s in fresh if s is not None]
            self.rounds += 1
            self.stop.wait(self.hold_s)
        for s in held:
            s.close()

    def __enter__(self) -> "Stranger":
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(30)


PROBE_LATENCIES_S: list[float] = []


def _probe(port: int) -> bool:
    """``/api/health`` over a fresh connection (as a monitor would), generous timeout; its
    latency is kept for the report."""
    import httpx

    t0 = time.monotonic()
    try:
        ok = httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=30.0).status_code == 200
    except httpx.HTTPError:
        return False
    PROBE_LATENCIES_S.append(time.monotonic() - t0)
    return ok


def test_a_stranger_holding_connections_locks_out_no_probe_and_no_peer(tmp_path):
    """Defect: with 300 idle sockets held ``/api/health`` answered 0 of 5 probes, and a
    restarted site 1 rejoined only 20.8 s later, after the attack. A stranger at
    127.0.0.2 now holds 500 websockets without a hello and 1000 half-open connections,
    reopened every 10 s; the site keeps at most its per-source quota of them, every probe
    is answered, and the restarted site 1 is heard again while the attack goes on."""
    n_ws, n_half = 500, 1000
    budget = _fd_budget(n_ws + n_half)
    scale = min(1.0, budget / (n_ws + n_half))
    n_ws, n_half = int(n_ws * scale), int(n_half * scale)
    p1, p2 = free_port(), free_port()
    started = []
    try:
        s2 = start_site(tmp_path, session=SESSION, site=2, device="sim", api_port=p2)
        started.append(s2)
        s1 = start_site(tmp_path, session=SESSION, site=1, device="sim", api_port=p1,
                        peers={2: f"ws://127.0.0.1:{p2}"})
        started.append(s1)
        wait_until(lambda: _heard(s2, 1), 40, "site 1 heard before the attack")
        assert _probe(p2)                                     # well-formed: answered
        PROBE_LATENCIES_S.clear()
        with Stranger(p2, n_ws, n_half) as stranger:
            wait_until(lambda: stranger.rounds >= 1, 120, "a round of the attack")
            answered = [_probe(p2) for _ in range(5)]
            os.killpg(s1.proc.pid, 9)                         # site 1 crashes ...
            s1.proc.wait(10)
            s1.client.close()
            wait_until(lambda: not _heard(s2, 1), 10, "site 1 silent")
            s1 = start_site(tmp_path, session=SESSION, site=1, device="sim", api_port=p1,
                            peers={2: f"ws://127.0.0.1:{p2}"})   # ... and is back
            started.append(s1)
            t0 = time.monotonic()
            wait_until(lambda: _heard(s2, 1), 60, "the restarted site 1 heard during the attack")
            heard_s = time.monotonic() - t0
            answered += [_probe(p2) for _ in range(5)]
            rounds = stranger.rounds
        def refused_per_source() -> int:
            return sum(v for k, v in _rejected(s2).items() if k.startswith("http:source"))

        # the first round alone: every connection past what the address may hold
        wait_until(lambda: refused_per_source() >= n_ws + n_half - MAX_PER_SOURCE, 30,
                   "the stranger's connections past its quota refused")
        rej, refused = _rejected(s2), refused_per_source()
        print(f"stranger: {rounds} rounds of {n_ws} websockets + {n_half} half-open from "
              f"{STRANGER}; probes answered {sum(answered)}/{len(answered)} (slowest "
              f"{max(PROBE_LATENCIES_S, default=0):.2f} s); restarted site 1 "
              f"heard {heard_s:.2f} s after it answered; refused per source {refused}; {rej}")
        assert all(answered)
    finally:
        for sp in reversed(started):
            sp.stop()


def test_a_host_that_is_not_the_sites_is_refused(tmp_path):
    """Defect: a DNS-rebinding request (``Host`` equal to the attacker's ``Origin``) was
    served. The site's own names are answered, ``--allowed-host`` names too, any other
    gets 421 (counted ``http:host``); ``/ws/peer`` is not asked (peers dial by any name)."""
    import httpx

    with site_process(tmp_path, session=SESSION, site=1, device="ws",
                      extra_args=["--allowed-host", "site1.example"]) as sp:
        url = f"{sp.base_url}/api/state"
        for host in (f"127.0.0.1:{sp.api_port}", f"localhost:{sp.api_port}", "site1.example"):
            assert httpx.get(url, headers={"Host": host}, timeout=10).status_code == 200
        evil = f"evil.example:{sp.api_port}"
        r = httpx.get(url, headers={"Host": evil, "Origin": f"http://{evil}"}, timeout=10)
        assert r.status_code == 421 and "box_pos" not in r.text
        assert _rejected(sp).get("http:host", 0) == 1
