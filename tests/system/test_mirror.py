"""The packet mirror as a process on loopback: links flow through it with the far host's
delay, a restart is survived by the endpoints re-registering on their own, strangers and
forgers get nothing and are counted, and a flood does not stop registered links. Each
test has its own mirror: no counter is shared between tests."""

from __future__ import annotations

import socket
import statistics
import subprocess
import sys
import time
from typing import Callable, Iterator

import pytest

from cohaptic.mirror.wire import KIND_SITE, Hello, encode_hello, wrap_data

from mirror_helpers import Endpoint, MirrorProcess, free_udp_port, random_link_id, raw_socket
from site_helpers import REPO, free_port, loop_clock, start_site, wait_healthy, wait_until

pytestmark = pytest.mark.timeout(240)
SESSION = "two-user-no-prediction"      # stable to beyond 180 ms (docs/beyond.md)


@pytest.fixture
def start_mirror(tmp_path) -> Iterator[Callable[..., MirrorProcess]]:
    """Starts a fresh mirror for this test alone (its flags as arguments); stops it after."""
    made: list[MirrorProcess] = []

    def start(*args: str) -> MirrorProcess:
        made.append(MirrorProcess(tmp_path, args))
        return made[-1].start()

    try:
        yield start
    finally:
        for m in made:
            m.stop()


@pytest.fixture
def mirror(start_mirror) -> MirrorProcess:
    return start_mirror()


@pytest.fixture
def endpoints() -> Iterator[list[Endpoint]]:
    made: list[Endpoint] = []
    try:
        yield made
    finally:
        for e in made:
            e.close()


def link(mirror: MirrorProcess, endpoints: list[Endpoint], **kw) -> tuple[Endpoint, Endpoint]:
    link_id = random_link_id()
    a = Endpoint(mirror, 1, link_id, **kw)
    b = Endpoint(mirror, 2, link_id, echo=True, **kw)
    endpoints += [a, b]
    return a, b


def flowing(e: Endpoint, more: int, timeout_s: float, what: str) -> None:
    start = e.count()
    wait_until(lambda: e.count() >= start + more, timeout_s, what)


def test_a_link_through_a_45_ms_mirror_has_a_180_ms_round_trip_between_its_sites(start_mirror,
                                                                                   endpoints):
    mirror = start_mirror("--delay-ms", "45")
    a, b = link(mirror, endpoints)

    def median_ms() -> float:
        return statistics.median(a.rtts_s[-100:]) * 1e3 if len(a.rtts_s) >= 100 else 0.0
    wait_until(lambda: 162.0 <= median_ms() <= 198.0, 60.0,
               f"the median RTT of the last 100 is not 180 ms +- 10 %: {median_ms():.1f} ms")
    row = next(r for r in mirror.status()["links"] if r["link"] == a.link_id)
    assert row["sites"] == [1, 2] and row["forwarded"] > 0


def test_three_sites_with_two_links_through_one_mirror_each_hear_only_their_peer(mirror, endpoints):
    link_12, link_13 = random_link_id(), random_link_id()
    one_a, two = Endpoint(mirror, 1, link_12), Endpoint(mirror, 2, link_12, echo=True)
    one_b, three = Endpoint(mirror, 1, link_13), Endpoint(mirror, 3, link_13, echo=True)
    endpoints += [one_a, two, one_b, three]
    for e in (two, three, one_a, one_b):
        flowing(e, 20, 30.0, f"site {e.site_id} on link {e.link_id:08x} heard nothing")
    rows = {r["link"]: r["sites"] for r in mirror.status()["links"]}
    assert rows == {link_12: [1, 2], link_13: [1, 3]}
    assert [e.foreign for e in (one_a, two, one_b, three)] == [0, 0, 0, 0]


def test_a_restarted_mirror_is_survived_by_the_endpoints_re_registering_by_themselves(
        mirror, endpoints):
    a, b = link(mirror, endpoints)
    flowing(b, 20, 30.0, "nothing reached b through the first mirror")
    mirror.stop()
    mirror.start()
    flowing(b, 20, 30.0, "nothing reached b after the mirror restarted")
    flowing(a, 20, 30.0, "nothing came back to a after the mirror restarted")
    assert mirror.status()["registrations"] >= 2


def test_an_unregistered_or_forged_source_gets_nothing_and_a_replay_moves_nothing(mirror, endpoints):
    a, b = link(mirror, endpoints)
    flowing(b, 10, 30.0, "the registered link did not flow")
    eve = raw_socket()
    try:
        addr = ("127.0.0.1", mirror.port)
        eve.sendto(wrap_data(a.link_id, b"T0"), addr)                 # not an endpoint
        eve.sendto(encode_hello("forged-token-0123", Hello(KIND_SITE, 3, a.link_id,
                                                            time.time_ns(), b"n" * 16)), addr)
        honest = a.reg.hello(time.monotonic())                       # captured on the wire
        a.sock.sendto(honest, addr)
        eve.sendto(honest, addr)                                     # replayed from elsewhere
        wait_until(lambda: mirror.drops("unregistered") >= 1 and mirror.drops("hello_auth") >= 1
                   and mirror.drops("hello_replay") >= 1, 30.0,
                   f"the drops were not counted: {mirror.status()['dropped']}")
        with pytest.raises(socket.timeout):
            eve.recvfrom(2048)
        row = next(r for r in mirror.status()["links"] if r["link"] == a.link_id)
        assert row["sites"] == [1, 2], "the replay moved an endpoint"
        flowing(b, 10, 30.0, "the registered link stopped after the replay")
    finally:
        eve.close()


def test_a_flood_is_counted_and_registered_links_keep_flowing(start_mirror, endpoints):
    mirror = start_mirror("--source-rate-hz", "200")    # the endpoints send 51 a second
    a, b = link(mirror, endpoints)
    flowing(b, 10, 30.0, "the registered link did not flow")
    addr = ("127.0.0.1", mirror.port)
    eve = raw_socket()

    def flood_until(sock: socket.socket, datagram: bytes, reason: str, more: int) -> None:
        """Bursts of 500 until the mirror has counted ``more`` drops for ``reason`` (what
        the kernel drops unread before the mirror runs is not the mirror's to count)."""
        target = mirror.drops(reason) + more
        deadline = time.monotonic() + 60.0
        while mirror.drops(reason) < target:
            assert time.monotonic() < deadline, f"the flood was not counted: {mirror.status()}"
            for _ in range(500):
                sock.sendto(datagram, addr)
            time.sleep(0.05)

    try:
        flood_until(eve, wrap_data(a.link_id, b"x" * 40), "unregistered", 2000)
        flood_until(a.sock, wrap_data(a.link_id, b"y"), "rate", 500)   # a registered source
        flowing(b, 20, 30.0, "the registered link stopped flowing after the flood")
        flowing(a, 20, 30.0, "the registered link's replies stopped after the flood")
    finally:
        eve.close()


def test_a_probe_measures_the_mirror_and_a_silent_host_is_one_line_and_exit_1(mirror, tmp_path):
    out = tmp_path / "path.toml"
    run = subprocess.run([sys.executable, "-m", "cohaptic.cli", "probe", mirror.url,
                          "--token-file", str(mirror.token_file), "--seconds", "1",
                          "--out", str(out)], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert run.returncode == 0, run.stderr
    assert "RTT mean / min / max" in run.stdout and out.exists()
    mirror.stop()
    run = subprocess.run([sys.executable, "-m", "cohaptic.cli", "probe", mirror.url,
                          "--token-file", str(mirror.token_file), "--seconds", "1"],
                         capture_output=True, text=True, timeout=60, cwd=REPO)
    assert run.returncode == 1 and run.stderr.count("\n") == 1 and "no answer" in run.stderr


def _via_site(tmp_path, mirror: MirrorProcess, site: int, peer: int, api_port: int,
              peer_port: int | None = None):
    return start_site(tmp_path, session=SESSION, site=site, device="sim", api_port=api_port,
                      peers={peer: f"ws://127.0.0.1:{peer_port}"} if peer_port else None,
                      extra_args=["--transport", "udp", "--udp-port", str(free_udp_port()),
                                  "--via", f"{peer}={mirror.url}",
                                  "--mirror-token-file", str(mirror.token_file)], wait=False)


def test_two_sites_through_a_45_ms_mirror_feel_180_ms_survive_its_restart_and_run_alone_without_it(
        start_mirror, tmp_path):
    mirror = start_mirror("--delay-ms", "45")
    p1, p2 = free_port(), free_port()
    sites = [_via_site(tmp_path, mirror, 2, 1, p2), _via_site(tmp_path, mirror, 1, 2, p1, p2)]
    try:
        for s in sites:
            wait_healthy(s)

        def rows():
            return [s.get("/api/peers")[0] for s in sites]

        def at_180_ms() -> bool:
            # the link's base delay (its 10th percentile, what the horizon follows: stalls
            # only make samples late) is 180 ms +- 10 %; the median also carries this
            # machine's load (198-212 ms at load 30-50), so it is only bounded
            rs = rows()
            return all(r["transport"] == "udp" and r["udp"] and r["udp"]["mirror"] == "registered"
                       and r["rtt_low_ms"] is not None and 162.0 <= r["rtt_low_ms"] <= 198.0
                       and 162.0 <= r["rtt_median_ms"] <= 300.0 for r in rs)
        wait_until(at_180_ms, 90.0, "not 180 ms +- 10 % through the mirror", poll_s=0.5)
        def coupled() -> bool:
            # once the couplers have faded in (weight 1) the copies agree within 20 mm; a
            # link that has only just come up is still fading in, its copies still apart
            syncs = [s.get("/api/metrics")["sync"] for s in sites]
            assert all(sync["peer_range"] == 0 for sync in syncs), syncs
            return all(min(sync["peer_weight"].values()) == 1.0
                       and max(sync["copy_discrepancy_m"].values()) < 0.02 for sync in syncs)
        wait_until(coupled, 30.0, "the copies did not couple through the mirror", poll_s=0.5)
        assert [r["sites"] for r in mirror.status()["links"]] == [[1, 2]]

        mirror.stop()                                  # the same mirror comes back
        mirror.start()

        def flowing_again() -> bool:        # the link may have been redialed meanwhile
            links = mirror.status()["links"]
            return (len(links) == 1 and links[0]["forwarded"] > 500
                    and all(r["udp"] and r["udp"]["mirror"] == "registered" and r["rx_hz"] > 50
                            for r in rows()))
        wait_until(flowing_again, 60.0, "the sites did not flow again through the restarted "
                   f"mirror: {rows()} {mirror.status()}", poll_s=0.5)

        mirror.stop()                                  # and now it is gone
        wait_until(lambda: all(r["udp"] and r["udp"]["mirror"] == "mirror unreachable"
                               for r in rows()), 30.0,
                   f"a silent mirror was not reported: {rows()}", poll_s=0.5)
        ticks = [loop_clock(s)[0] for s in sites]
        wait_until(lambda: all(loop_clock(s)[0] > t + 500 for s, t in zip(sites, ticks)), 30.0,
                   "a site stopped running without its mirror")
        assert all(s.get("/api/health")["status"] == "ok" for s in sites)
    finally:
        for s in sites:
            s.stop()
