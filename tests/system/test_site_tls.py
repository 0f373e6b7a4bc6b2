"""TLS between sites, with real ``cohaptic site`` processes on loopback.

``cohaptic certs`` makes a session CA and site certificates; two sites given them link
over ``wss://`` and hear each other (packets taken at both ends); the API and
``/ws/device`` answer over TLS; a site whose certificate another CA signed is refused,
with the reason in ``/api/peers``; a peer client with a foreign certificate fails the
handshake, and one with no certificate is refused at ``/ws/peer`` (counted ``peer:tls``).
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import ssl
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from site_helpers import REPO, TOKEN, free_port, start_site

pytestmark = pytest.mark.timeout(240)

SESSION = "two-user-prediction"
START_S = 60.0


def _certs(out: Path, *hosts: str) -> Path:
    args = [sys.executable, "-m", "cohaptic.cli", "certs", "--sites", "2", "--out", str(out)]
    for h in hosts:
        args += ["--host", h]
    done = subprocess.run(args, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return out


def _tls_args(certs: Path, site: int, ca: Path | None = None) -> list[str]:
    return ["--tls-cert", str(certs / f"site{site}.pem"), "--tls-key", str(certs / f"site{site}.key"),
            "--tls-ca", str(ca or certs / "ca.pem")]


def _https(sp, ca: Path) -> None:
    """Point the helper's client at https, trusting the session CA, and wait for health."""
    sp.client.close()
    sp.client = httpx.Client(base_url=f"https://127.0.0.1:{sp.api_port}", timeout=30.0,
                             verify=ssl.create_default_context(cafile=str(ca)))
    deadline = time.monotonic() + START_S
    error = ""
    while time.monotonic() < deadline:
        assert sp.alive(), sp.log()
        try:
            if sp.client.get("/api/health", timeout=2.0).status_code == 200:
                return
        except httpx.HTTPError as exc:
            error = repr(exc)
        time.sleep(0.2)
    raise AssertionError(f"site {sp.site_id} not healthy over https ({error}):\n{sp.log()}")


def _peer(sp, j: int) -> dict:
    return next(p for p in sp.get("/api/peers") if p["site"] == j)


def _wait(pred, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, what
        time.sleep(0.2)


def _start(tmp_path: Path, site: int, args: list[str], peers: dict[int, str] | None = None,
           port: int | None = None):
    return start_site(tmp_path, session=SESSION, site=site, device="sim", peers=peers,
                      extra_args=args, wait=False, api_port=port)


def test_certs_name_the_hosts_and_chain_to_the_ca(tmp_path):
    from cryptography import x509

    certs = _certs(tmp_path / "c", "site2.example.org", "10.1.2.3")
    ca = x509.load_pem_x509_certificate((certs / "ca.pem").read_bytes())
    for i in (1, 2):
        cert = x509.load_pem_x509_certificate((certs / f"site{i}.pem").read_bytes())
        assert cert.issuer == ca.subject
        cert.verify_directly_issued_by(ca)               # signed by the session CA
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert set(san.get_values_for_type(x509.DNSName)) == {"localhost", "site2.example.org"}
        assert set(san.get_values_for_type(x509.IPAddress)) == {
            ipaddress.ip_address("127.0.0.1"), ipaddress.ip_address("10.1.2.3")}
        assert oct((certs / f"site{i}.key").stat().st_mode & 0o777) == "0o600"


def test_two_sites_link_over_tls_and_a_foreign_ca_is_refused(tmp_path):
    certs = _certs(tmp_path / "c")
    foreign = _certs(tmp_path / "f")
    ca = certs / "ca.pem"
    p2, p3 = free_port(), free_port()
    s2 = _start(tmp_path, 2, _tls_args(certs, 2), port=p2)
    # a "site 2" whose certificate and CA come from another certs run
    s2x = _start(tmp_path, 2, _tls_args(foreign, 2), port=p3)
    try:
        _https(s2, ca)
        _https(s2x, foreign / "ca.pem")
        s1 = _start(tmp_path, 1, _tls_args(certs, 1), peers={2: f"wss://127.0.0.1:{p2}"})
        s1x = _start(tmp_path, 1, _tls_args(certs, 1), peers={2: f"wss://127.0.0.1:{p3}"})
        try:
            _https(s1, ca)
            _https(s1x, ca)
            # heard: packets taken at both ends of the TLS link
            _wait(lambda: _peer(s1, 2)["connected"] and _peer(s2, 1)["connected"], 45,
                  f"no TLS link: {_peer(s1, 2)}")
            _wait(lambda: (_peer(s1, 2)["rx_hz"] or 0) > 60 and (_peer(s2, 1)["rx_hz"] or 0) > 60,
                  30, f"packets not flowing: {_peer(s1, 2)} / {_peer(s2, 1)}")
            assert _peer(s1, 2)["url"].startswith("wss://")
            # the foreign site is refused, and /api/peers says why
            _wait(lambda: "session CA" in (_peer(s1x, 2)["last_error"] or ""), 45,
                  f"no TLS reason: {_peer(s1x, 2)}")
            assert not _peer(s1x, 2)["connected"]
            assert "TLS" in s1x.log() and "not signed by the session CA" in s1x.log()
            # plain http on the TLS port is no way around it
            with pytest.raises(httpx.HTTPError):
                httpx.get(f"http://127.0.0.1:{p2}/api/health", timeout=5.0)
        finally:
            s1.stop()
            s1x.stop()
    finally:
        s2.stop()
        s2x.stop()


def test_peer_clients_need_a_session_certificate_and_devices_use_wss(tmp_path):
    import websockets

    from cohaptic.devices import ws_protocol as W
    from cohaptic.security.tls import explain_tls_error

    certs = _certs(tmp_path / "c")
    foreign = _certs(tmp_path / "f")
    ca = certs / "ca.pem"
    port = free_port()
    s2 = start_site(tmp_path, session=SESSION, site=2, device="ws", api_port=port,
                    extra_args=_tls_args(certs, 2), wait=False)
    try:
        _https(s2, ca)

        def context(cert_dir: Path | None, as_site: int = 1) -> ssl.SSLContext:
            ctx = ssl.create_default_context(cafile=str(ca))
            if cert_dir is not None:
                ctx.load_cert_chain(str(cert_dir / f"site{as_site}.pem"),
                                    str(cert_dir / f"site{as_site}.key"))
            return ctx

        async def hello_as_site_1(cert_site: int) -> dict:
            """A signed hello claiming site 1 over a session certificate of ``cert_site``."""
            from cohaptic.bridge.handshake import encode_hello
            from cohaptic.bridge.identity import sign_hello
            from cohaptic.security.site_secrets import link_secret

            fp = s2.get("/api/session")["fingerprint"]
            async with websockets.connect(f"wss://127.0.0.1:{port}/ws/peer",
                                          ssl=context(certs, cert_site), open_timeout=10) as ws:
                text, _ = sign_hello(encode_hello(1, fp, TOKEN, SESSION, 5),
                                     link_secret(1, 2, TOKEN), 2)
                await ws.send(text)
                return json.loads(await asyncio.wait_for(ws.recv(), 10))

        async def scenario() -> tuple[str, tuple[int | None, str], dict]:
            url = f"wss://127.0.0.1:{port}"
            # a foreign client certificate: the TLS handshake itself fails
            with pytest.raises((ssl.SSLError, OSError, websockets.InvalidHandshake,
                                websockets.ConnectionClosed)) as info:
                async with websockets.connect(url + "/ws/peer", ssl=context(foreign),
                                              open_timeout=10) as ws:
                    await ws.recv()
            foreign_error = explain_tls_error(info.value, over_tls=True) or repr(info.value)
            # the session's certificate of site 1 is taken; site 2's, claiming site 1, is not
            assert (await hello_as_site_1(1))["type"] == "accept"
            wrong = await hello_as_site_1(2)
            assert wrong["type"] == "refuse" and wrong["reason"] == "identity", wrong
            assert "'site 2'" in wrong["detail"]
            # no client certificate: TLS is fine, but /ws/peer refuses it
            async with websockets.connect(url + "/ws/peer", ssl=context(None),
                                          open_timeout=10) as ws:
                with pytest.raises(websockets.ConnectionClosed):
                    await asyncio.wait_for(ws.recv(), 10)
                closed = (ws.close_code, ws.close_reason or "")
            # a device client over wss (no client certificate needed: the token holds it)
            async with websockets.connect(url + "/ws/device", ssl=context(None),
                                          open_timeout=10) as ws:
                await ws.send(W.encode_hello(token=TOKEN, name="tls-test", dof=3,
                                             workspace_m=((-0.2, -0.2, -0.2), (0.2, 0.2, 0.2)),
                                             max_force_n=5.0, rate_hz=1000.0))
                welcome = json.loads(await asyncio.wait_for(ws.recv(), 10))
                for k in range(200):
                    await ws.send(W.encode_sample(seq=k, t_s=k * 1e-3,
                                                  position_m=(0.0, -0.05, 0.0)))
                    await asyncio.sleep(1e-3)
                force = json.loads(await asyncio.wait_for(ws.recv(), 10))
            return foreign_error, closed, {"welcome": welcome, "force": force}

        foreign_error, closed, device = asyncio.run(scenario())
        # what a dialing site would show in /api/peers
        assert "refused this site's certificate" in foreign_error, foreign_error
        assert closed[0] == 1008 and "client certificate" in closed[1], closed
        assert s2.get("/api/metrics")["rejected"].get("peer:tls", 0) >= 1
        assert device["welcome"]["type"] == "welcome" and device["welcome"]["site"] == 2
        assert device["force"]["type"] == "force"
        _wait(lambda: s2.get("/api/state")["device"].get("connected") is not False, 10,
              "device not seen")
    finally:
        s2.stop()


def test_demo_runs_its_three_sites_over_tls(tmp_path):
    import re

    from cohaptic.commands.demo import free_port_block

    base = free_port_block()
    proc = subprocess.Popen([sys.executable, "-m", "cohaptic.cli", "demo", "--tls", "--headless",
                             "--api-port-base", str(base), "--duration-s", "60"], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        lines: list[str] = []
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("ready:") or len(lines) > 200:
                break
        text = "".join(lines)
        assert "over TLS (wss://)" in text, text
        ca = Path(re.search(r"session CA: (\S+)", text).group(1))
        client = httpx.Client(base_url=f"https://127.0.0.1:{base}", timeout=10.0,
                              verify=ssl.create_default_context(cafile=str(ca)))

        def mesh_up() -> bool:
            peers = client.get("/api/peers").json()
            return len(peers) == 2 and all(p["connected"] and (p["rx_hz"] or 0) > 60
                                           for p in peers)

        _wait(mesh_up, 60, f"site 1's links over TLS: {client.get('/api/peers').text}")
        assert all(p["url"] is None or p["url"].startswith("wss://")
                   for p in client.get("/api/peers").json())
        client.close()
    finally:
        proc.send_signal(2)
        assert proc.wait(30) == 0
    assert not ca.parent.exists()          # the certificates and keys went with the sites
