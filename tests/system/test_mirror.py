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

from mirror_helpers import MIRROR_TOKEN, Endpoint, MirrorProcess, random_link_id, raw_socket
from site_helpers import REPO, wait_until

pytestmark = pytest.mark.timeout(120)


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
    wait_until(lambda: len(a.rtts_s) >= 100, 60.0, "a's datagrams did not come back via b")
    median_ms = statistics.median(a.rtts_s[-100:]) * 1e3
    assert 162.0 <= median_ms <= 198.0, f"median RTT {median_ms:.1f} ms, expected 180 ms +- 10 %"
    row = next(r for r in mirror.status()["links"] if r["link"] == a.link_id)
    assert row["sites"] == [1, 2] and row["forwarded"] > 0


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


def test_a_flood_is_counted_and_registered_links_keep_flowing(mirror, endpoints):
    a, b = link(mirror, endpoints)
    flowing(b, 10, 30.0, "the registered link did not flow")
    addr = ("127.0.0.1", mirror.port)
    eve = raw_socket()
    try:
        junk = wrap_data(a.link_id, b"x" * 40)
        before = mirror.drops("unregistered")
        for _ in range(20_000):
            eve.sendto(junk, addr)
        for _ in range(3000):                    # a registered source far over its budget
            a.sock.sendto(wrap_data(a.link_id, b"y"), addr)
        wait_until(lambda: mirror.drops("unregistered") >= before + 1000, 30.0,
                   f"the flood was not counted: {mirror.status()['dropped']}")
        wait_until(lambda: mirror.drops("rate") >= 1, 30.0, "the over-budget source was not "
                   f"counted as rate: {mirror.status()['dropped']}")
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
