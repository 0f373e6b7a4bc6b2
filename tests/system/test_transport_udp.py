"""The datagram transport between two real sites on loopback: with ``--transport udp`` the
peer packets travel as sealed datagrams, the copies couple and the round trip is the
emulated one; forged, garbage and replayed datagrams are counted under their reasons
while the real peer keeps flowing; ``auto`` stays on the websocket when datagrams cannot
get through (the peer announces a closed port) and the link still couples; ``udp``
towards a ``ws``-only site is refused as ``transport``; bad settings are one line."""

from __future__ import annotations

import os
import socket
import struct
import subprocess
import sys
import time

import pytest

from cohaptic.bridge.datagram import FRAME_DATAGRAM_SIZE, KIND_FRAME, encode_header
from site_helpers import free_port, start_site, wait_healthy, wait_until

SESSION = "two-user-no-prediction"        # stable at any delay: the test is the transport
EMULATED_RTT_MS = 176.0


def _pair(tmp_path, args1=(), args2=(), *, emulate: bool = True):
    """Sites 2 then 1 (1 dials 2), started together; both stopped by the caller."""
    p2 = free_port()
    common = ("--emulate-links",) if emulate else ()
    s2 = start_site(tmp_path, session=SESSION, site=2, device="sim", api_port=p2,
                    extra_args=(*common, *args2), wait=False)
    try:
        s1 = start_site(tmp_path, session=SESSION, site=1, device="sim",
                        peers={2: f"ws://127.0.0.1:{p2}"}, extra_args=(*common, *args1),
                        wait=False)
    except BaseException:
        s2.stop()
        raise
    try:
        wait_healthy(s2)
        wait_healthy(s1)
    except BaseException:
        s1.stop()
        s2.stop()
        raise
    return s1, s2


def _peer(site) -> dict:
    return site.get("/api/peers")[0]


def _rejected(site) -> dict:
    return site.get("/api/metrics")["rejected"]


def _coupled(sites) -> bool:
    return all(s.get("/api/metrics")["sync"]["peer_weight"].get(str(3 - s.site_id)) == 1.0
               for s in sites)


@pytest.fixture(scope="module")
def udp_pair(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("udp")
    s1, s2 = _pair(tmp, ("--transport", "udp", "--udp-port", "0"),
                   ("--transport", "udp", "--udp-port", "0"))
    try:
        wait_until(lambda: _peer(s1)["connected"] and _peer(s2)["connected"], 30,
                   f"the link never came up:\n{s1.log()}\n{s2.log()}")
        yield s1, s2
    finally:
        s1.stop()
        s2.stop()


def test_udp_carries_the_packets_and_the_copies_couple(udp_pair):
    s1, s2 = udp_pair
    for s in (s1, s2):
        p = _peer(s)
        assert p["transport"] == "udp" and p["transport_reason"] == "required (--transport udp)", p
    wait_until(lambda: _coupled((s1, s2)), 20, "the peer copies never faded in")
    before = {s.site_id: s.get("/api/metrics")["sync"]["peer_packets"] for s in (s1, s2)}
    wait_until(lambda: all(_peer(s)["udp"]["frames_rx"] > 200 for s in (s1, s2)), 20,
               "too few datagrams arrived")
    for s in (s1, s2):
        assert s.get("/api/metrics")["sync"]["peer_packets"] > before[s.site_id]
        p = _peer(s)
        assert p["udp"]["frames_rx"] <= p["received"] + p["duplicates"]
    # the copies agree (two-user-no-prediction is stable at this delay): under a few cm
    wait_until(lambda: all(s.get("/api/metrics")["sync"]["copy_discrepancy_m"]["%d" % (3 - s.site_id)]
                           < 0.03 for s in (s1, s2)), 20, "the copies never agreed")


def test_the_round_trip_is_measured_on_the_datagrams(udp_pair):
    s1, _ = udp_pair
    wait_until(lambda: (_peer(s1)["rtt_min_ms"] or 0.0) > 0.0 and _peer(s1)["received"] > 250,
               20, "no RTT measured")
    p = _peer(s1)
    # each direction is held its emulated delay (the emulator releases up to its 2 ms
    # timer lead early, a single frame about a millisecond more: measured minima 171.6-
    # 172.0 ms at load 23); the smallest of hundreds of samples is the path itself,
    # whatever the machine's load
    assert EMULATED_RTT_MS - 10.0 <= p["rtt_min_ms"] <= EMULATED_RTT_MS + 30.0, p
    assert p["loss"] == 0.0, p


def _sniffer(port: int) -> socket.socket | None:
    """Loopback datagrams to ``port`` as the kernel carries them (needs CAP_NET_RAW)."""
    try:
        s = socket.socket(socket.AF_PACKET, socket.SOCK_DGRAM, socket.htons(0x0800))
        s.bind(("lo", 0))
    except (PermissionError, OSError, AttributeError):
        return None
    s.settimeout(0.5)
    return s


def _capture(sniffer: socket.socket, src_port: int, dst_port: int, timeout_s: float) -> bytes:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            pkt = sniffer.recv(4096)
        except socket.timeout:
            continue
        ihl = (pkt[0] & 0x0F) * 4
        if len(pkt) < ihl + 8 or pkt[9] != 17:
            continue
        sport, dport = struct.unpack_from("!HH", pkt, ihl)
        payload = pkt[ihl + 8:]
        if (sport, dport) == (src_port, dst_port) and len(payload) == FRAME_DATAGRAM_SIZE:
            return payload
    raise AssertionError(f"no datagram {src_port}->{dst_port} seen on lo")


def _as_peer(peer_port: int) -> socket.socket:
    """A socket sending from the peer's own address (its port, shared by SO_REUSEPORT)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    s.bind(("127.0.0.1", peer_port))
    return s


def test_forged_garbage_and_replayed_datagrams_are_counted_and_the_peer_keeps_flowing(udp_pair):
    s1, s2 = udp_pair
    port1 = s1.get("/api/metrics")["bridge"]["udp"]["port"]
    port2 = s2.get("/api/metrics")["bridge"]["udp"]["port"]
    rej0, peer0 = _rejected(s1), _peer(s1)
    sniffer = _sniffer(port1)
    replay = _capture(sniffer, port2, port1, 10.0) if sniffer is not None else None
    if sniffer is not None:
        sniffer.close()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:   # another address
        for _ in range(100):
            stranger.sendto(b"garbage" * 10, ("127.0.0.1", port1))
    spoof = _as_peer(port2)
    try:
        target = ("127.0.0.1", port1)
        spoof.sendto(b"short", target)                                   # udp_size
        forged = encode_header(KIND_FRAME, 2, 10**12)
        spoof.sendto(forged + os.urandom(FRAME_DATAGRAM_SIZE - len(forged)), target)   # udp_auth
        if replay is not None:
            spoof.sendto(replay, target)                                 # udp_replay
    finally:
        spoof.close()

    def grew(reason: str) -> bool:
        return _rejected(s1).get(f"peer:{reason}", 0) > rej0.get(f"peer:{reason}", 0)

    reasons = ["udp_source", "udp_rate", "udp_size", "udp_auth"] + (["udp_replay"] if replay else [])
    wait_until(lambda: all(grew(r) for r in reasons), 15,
               f"not every drop counted: {_rejected(s1)} (before: {rej0})")
    # the real peer: still linked on the same connection, still taken
    wait_until(lambda: _peer(s1)["received"] > peer0["received"] + 100, 20,
               "the real peer stopped flowing")
    p = _peer(s1)
    assert p["connected"] and p["connects"] == peer0["connects"] and p["transport"] == "udp", p
    assert "udp_auth" in p["rejected"] and p["rejected"].get("range", 0) == 0, p
    if replay is None:
        pytest.skip("replay not tried: no CAP_NET_RAW to capture a datagram on lo "
                    "(the other drops were checked)")


FLOOD_S = 2.0


def test_a_strangers_flood_fills_the_strangers_socket_not_the_peers(udp_pair):
    """A stranger floods site 1's port as fast as one process can: the strangers' socket
    is read within its budget (200 per 0.1 s) and the kernel drops the rest there, while
    the peer's own socket loses nothing."""
    from cohaptic.bridge.datagram import STRANGER_READS_PER_WINDOW, STRANGER_WINDOW_S

    s1, _ = udp_pair
    port1 = s1.get("/api/metrics")["bridge"]["udp"]["port"]
    m0, p0 = s1.get("/api/metrics"), _peer(s1)
    code = ("import socket, time\n"
            "s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
            f"a, d, end, n = ('127.0.0.1', {port1}), b'x' * {FRAME_DATAGRAM_SIZE}, "
            f"time.monotonic() + {FLOOD_S}, 0\n"
            "while time.monotonic() < end and n < 2_000_000:\n"
            "    for _ in range(500):\n"
            "        s.sendto(d, a)\n"
            "    n += 500\n"
            "print(n)\n")
    t0 = time.monotonic()
    sent = int(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                              timeout=60).stdout)
    elapsed = time.monotonic() - t0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as late:   # reports the last drops
        time.sleep(0.3)
        late.sendto(b"!", ("127.0.0.1", port1))
    rej0 = m0["rejected"]

    def dropped() -> int:
        rej = _rejected(s1)
        return sum(rej.get(k, 0) - rej0.get(k, 0)
                   for k in ("peer:udp_source", "peer:udp_rate", "peer:udp_unread"))

    # (loopback may also drop some in its backlog queue, which no socket counts)
    wait_until(lambda: dropped() >= min(sent, 1000) // 2, 15,
               f"the flood was not counted: sent {sent}, counted {dropped()}")
    reads = s1.get("/api/metrics")["bridge"]["udp"]["stranger_reads"] - m0["bridge"]["udp"]["stranger_reads"]
    windows = (time.monotonic() - t0) / STRANGER_WINDOW_S + 2
    assert reads <= STRANGER_READS_PER_WINDOW * windows, (reads, elapsed)
    p = _peer(s1)
    assert p["udp"]["kernel_drops"] == p0["udp"]["kernel_drops"], p["udp"]
    assert p["loss"] == 0.0 and p["connects"] == p0["connects"] and p["transport"] == "udp", p
    wait_until(lambda: _peer(s1)["udp"]["frames_rx"] > p0["udp"]["frames_rx"] + 125, 20,
               "the peer stopped flowing")


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_auto_stays_on_the_websocket_when_datagrams_do_not_get_through(tmp_path):
    closed = _free_udp_port()            # site 2 tells site 1 to send where nobody listens
    s1, s2 = _pair(tmp_path, ("--transport", "auto", "--udp-port", "0"),
                   ("--transport", "auto", "--udp-port", "0", "--udp-announce-port", str(closed)))
    try:
        wait_until(lambda: _peer(s1)["connected"] and _peer(s2)["connected"], 30,
                   f"the link never came up:\n{s1.log()}\n{s2.log()}")
        wait_until(lambda: _coupled((s1, s2)), 20, "the peer copies never faded in over ws")
        wait_until(lambda: _peer(s1)["udp"]["probes_tx"] >= 20, 20, "no probes sent")
        for s in (s1, s2):
            p = _peer(s)
            assert p["transport"] == "ws", p
            assert p["udp"]["frames_rx"] == 0 and p["udp"]["probes_rx"] == 0, p
            assert p["received"] > 100 and p["rtt_min_ms"] is not None, p
        assert "no datagram from site" in _peer(s1)["transport_reason"]
        assert _rejected(s1).get("peer:udp_source", 0) > 0     # site 2's probes, from elsewhere
    finally:
        s1.stop()
        s2.stop()


def test_udp_towards_a_websocket_only_site_is_refused_as_transport(tmp_path):
    s1, s2 = _pair(tmp_path, ("--transport", "udp", "--udp-port", "0"), ("--transport", "ws"),
                   emulate=False)
    try:
        wait_until(lambda: "transport" in (_peer(s1)["last_error"] or ""), 30,
                   f"no transport refusal: {_peer(s1)}")
        wait_until(lambda: _rejected(s2).get("peer:refused_transport", 0) >= 1
                   and _rejected(s1).get("peer:refused_transport", 0) >= 1, 15,
                   f"refusal not counted: {_rejected(s1)} {_rejected(s2)}")
        assert not _peer(s1)["connected"] and not _peer(s2)["connected"]
        assert _peer(s1)["connects"] == 0
    finally:
        s1.stop()
        s2.stop()


def test_bad_transport_settings_are_one_line_and_exit_2(tmp_path):
    token = tmp_path / "token"
    token.write_text("bad-settings-token\n")
    held = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    held.bind(("127.0.0.1", 0))
    taken = held.getsockname()[1]
    cases = {
        "--transport": (["--transport", "carrier-pigeon"], {}),
        "--udp-port": (["--udp-port", "70000"], {}),
        "not a port": (["--udp-port", "eighty"], {}),
        "COHAPTIC_TRANSPORT": ([], {"COHAPTIC_TRANSPORT": "tcp"}),
        f"127.0.0.1:{taken}": (["--transport", "udp", "--udp-port", str(taken)], {}),
    }
    procs = {}
    try:
        for want, (args, env) in cases.items():
            argv = [sys.executable, "-m", "cohaptic.cli", "site", "--session", SESSION,
                    "--site", "1", "--api-port", str(free_port()), "--device", "sim",
                    "--no-viewer", "--token-file", str(token), *args]
            procs[want] = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                           env=dict(os.environ, **env), text=True)
        for want, proc in procs.items():
            out, err = proc.communicate(timeout=120)
            lines = err.strip().splitlines()
            assert proc.returncode == 2 and len(lines) == 1 and want in lines[0], (want, out, err)
    finally:
        held.close()
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
