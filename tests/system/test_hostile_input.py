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
from cohaptic.site.api.http_limits import HEAD_TIMEOUT_S
from site_helpers import TOKEN, free_port, site_process, start_site, wait_until

pytestmark = pytest.mark.timeout(240)

SESSION = "two-user-prediction"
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
        head = (b"PUT /api/session/gains HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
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
        for k in range(300):
            s = socket.create_connection(("127.0.0.1", sp.api_port), timeout=HEAD_TIMEOUT_S + 10)
            if k % 2:
                s.sendall(b"GET /api/health HTTP/1.1\r\nHost: x\r\n")   # a head that never ends
            socks.append(s)
        assert sp.get("/api/health")["status"] == "ok"
        t0 = time.monotonic()
        closed = sum(1 for s in socks if _hung_up(s))
        waited = time.monotonic() - t0
        for s in socks:
            s.close()
        print(f"{closed} of {len(socks)} half-open connections closed after {waited:.1f} s")
        assert closed == len(socks) and waited < HEAD_TIMEOUT_S + 8
        rej = _rejected(sp)
        assert rej.get("http:head_timeout", 0) + rej.get("http:connection_limit", 0) >= 300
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
