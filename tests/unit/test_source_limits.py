"""What one client address may hold before it authenticates (SourceLimits), which Host
names a site answers to, and link up/down lines kept to one per interval."""

from __future__ import annotations

import logging

from cohaptic.bridge.log_limit import RateLimitedLog
from cohaptic.security.hosts import host_allowed, normalise_hosts
from cohaptic.site.api.http_limits import SourceLimits


def test_one_address_is_bounded_and_others_and_authenticated_ones_are_not():
    lim = SourceLimits(per_source=4, half_open=2, total=100)
    a = [("127.0.0.2", p) for p in range(10)]
    assert [lim.admit(c) for c in a[:3]] == [None, None, "source_half_open"]
    lim.head_complete(a[0])
    lim.head_complete(a[1])
    assert [lim.admit(c) for c in a[2:6]] == [None, None, "source_limit", "source_limit"]
    assert lim.held("127.0.0.2") == (4, 2)
    assert lim.admit(("127.0.0.1", 1)) is None          # another address: its own quota
    lim.authenticated(list(a[0]))                        # a peer past its hello (ASGI list)
    lim.authenticated(list(a[0]))                        # twice: no effect
    assert lim.held("127.0.0.2") == (3, 2) and lim.total == 4
    lim.release(a[1])
    lim.release(a[0])                                    # already gone: no effect
    assert lim.total == 3 and lim.admit(None) is None


def test_the_total_bounds_all_addresses():
    lim = SourceLimits(per_source=10, half_open=10, total=3)
    assert [lim.admit((f"10.0.0.{k}", 1)) for k in range(4)] == [None, None, None,
                                                                 "connection_limit"]


def test_hosts_ip_literals_localhost_and_allowed_names_only():
    extra = normalise_hosts(["Site1.Example:8001"])
    for ok in (None, "127.0.0.1:8001", "[::1]:8001", "localhost", "LOCALHOST:1",
               "site1.example", "10.1.2.3"):
        assert host_allowed(ok, extra), ok
    for bad in ("evil.example:8001", "127.0.0.1.evil.example", "site2.example", ""):
        assert not host_allowed(bad, extra), bad


def test_link_lines_once_per_interval_with_the_count_held_back(caplog):
    now = [0.0]
    lim = RateLimitedLog(logging.getLogger("t"), 10.0, clock=lambda: now[0])
    with caplog.at_level(logging.INFO, "t"):
        for k in range(50):                  # a link flapping 5 times a second for 10 s
            now[0] = k * 0.2
            lim.info(("up", 2), "link up")
        now[0] = 10.5
        lim.info(("up", 2), "link up")
    assert [r.getMessage() for r in caplog.records] == [
        "link up", "link up (49 more like it in the last 10 s)"]
    assert all(r.levelno == logging.INFO for r in caplog.records)
