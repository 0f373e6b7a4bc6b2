"""The mirror's wire format and forwarding table, without sockets: who registers, what is
forwarded where, what is dropped and counted, and that nothing is amplified."""

from __future__ import annotations

import secrets

import pytest

from cohaptic.mirror.client import Registration, parse_udp_url
from cohaptic.mirror.table import DROP_REASONS, ForwardingTable
from cohaptic.mirror.wire import (ACK_SIZE, HELLO_SIZE, KIND_PROBE, KIND_SITE, Hello, check_ack,
                                  decode_echo, decode_hello, encode_echo, encode_hello, link_id_for,
                                  unwrap_data, verify_hello, wrap_data)

TOKEN = "mirror-token-for-tests"
WALL_NS = 1_800_000_000 * 10**9
A, B, C, EVE = ("10.0.0.1", 4001), ("10.0.0.2", 4002), ("10.0.0.3", 4003), ("10.9.9.9", 6666)


def hello(site: int, link: int = 7, *, kind: int = KIND_SITE, t_ns: int = WALL_NS,
          token: str = TOKEN) -> bytes:
    return encode_hello(token, Hello(kind, site, link, t_ns, secrets.token_bytes(16)))


def registered(table: ForwardingTable, link: int = 7, now: float = 0.0) -> None:
    assert table.receive(hello(1, link), A, now, WALL_NS) is not None
    assert table.receive(hello(2, link, t_ns=WALL_NS + 1), B, now, WALL_NS) is not None


def test_a_hello_round_trips_through_its_wire_format_and_its_mac_binds_every_field():
    h = Hello(KIND_SITE, 3, 0xDEADBEEF, WALL_NS, bytes(range(16)))
    data = encode_hello(TOKEN, h)
    assert len(data) == HELLO_SIZE == 68
    assert decode_hello(data) == h and verify_hello(TOKEN, data)
    assert not verify_hello("another-token-xyz", data)
    for i in range(HELLO_SIZE - 32):          # flip any bit of the body: the MAC fails
        forged = bytearray(data)
        forged[i] ^= 0x01
        assert decode_hello(bytes(forged)) is None or not verify_hello(TOKEN, bytes(forged))


def test_the_ack_is_smaller_than_the_hello_it_answers_and_the_registration_takes_only_its_own():
    assert ACK_SIZE < HELLO_SIZE
    table = ForwardingTable(TOKEN)
    reg = Registration(TOKEN, KIND_SITE, 1, 7)
    dest, ack = table.receive(reg.hello(0.0, WALL_NS), A, 0.0, WALL_NS)
    assert dest == A and len(ack) == ACK_SIZE
    assert check_ack(TOKEN, ack, 8) is None and check_ack("another-token-xyz", ack, 7) is None
    assert not reg.reachable(0.0)
    assert reg.on_ack(ack, 0.5) and reg.reachable(0.5) and not reg.reachable(10.0)
    assert not reg.on_ack(ack, 0.6), "an ACK is taken once"


def test_datagrams_go_to_the_other_endpoint_of_their_link_unchanged():
    table = ForwardingTable(TOKEN)
    registered(table)
    packet = wrap_data(7, b"sealed bytes")
    assert table.receive(packet, A, 0.1, WALL_NS) == (B, packet)
    assert table.receive(packet, B, 0.1, WALL_NS) == (A, packet)
    assert unwrap_data(packet) == (7, b"sealed bytes")
    link = table.status()["links"][0]
    assert (link["sites"], link["forwarded"], link["dropped"]) == ([1, 2], 2, 0)


def test_unregistered_forged_and_replayed_get_nothing_and_each_is_counted_by_reason():
    table = ForwardingTable(TOKEN)
    registered(table)
    assert table.receive(wrap_data(7, b"x"), EVE, 0.1, WALL_NS) is None        # not an endpoint
    assert table.receive(wrap_data(8, b"x"), A, 0.1, WALL_NS) is None          # not its link
    assert table.receive(b"garbage", EVE, 0.1, WALL_NS) is None
    assert table.receive(hello(3, token="forged-token-xyz"), EVE, 0.1, WALL_NS) is None
    replay = hello(1, t_ns=WALL_NS + 5)
    assert table.receive(replay, A, 0.1, WALL_NS) is not None
    assert table.receive(replay, EVE, 0.2, WALL_NS) is None                    # same nonce
    assert table.receive(hello(1, t_ns=WALL_NS + 2), A, 0.2, WALL_NS) is None  # older than last
    assert table.receive(hello(1, t_ns=WALL_NS - 60 * 10**9), A, 0.2, WALL_NS) is None  # stale
    d = table.status()["dropped"]
    assert set(d) == set(DROP_REASONS)
    assert (d["unregistered"], d["hello_auth"], d["hello_replay"]) == (3, 1, 3)
    assert table.receive(wrap_data(7, b"x"), A, 0.3, WALL_NS) == (B, wrap_data(7, b"x"))


def test_a_third_site_cannot_join_a_link_and_a_lone_endpoint_has_no_peer():
    table = ForwardingTable(TOKEN)
    assert table.receive(hello(1), A, 0.0, WALL_NS) is not None
    assert table.receive(wrap_data(7, b"x"), A, 0.1, WALL_NS) is None
    assert table.receive(hello(2, t_ns=WALL_NS + 1), B, 0.1, WALL_NS) is not None
    assert table.receive(hello(3, t_ns=WALL_NS + 2), C, 0.1, WALL_NS) is None
    assert table.drops["no_peer"] == 1 and table.drops["link_full"] == 1


def test_a_source_over_its_rate_is_dropped_as_rate_and_recovers_with_time():
    table = ForwardingTable(TOKEN, source_rate_per_s=100.0, source_burst=10.0)
    registered(table)
    out = [table.receive(wrap_data(7, b"x"), A, 1.0, WALL_NS) for _ in range(50)]
    assert sum(o is not None for o in out) == 10 and table.drops["rate"] == 40
    assert table.receive(wrap_data(7, b"x"), A, 1.5, WALL_NS) is not None
    assert table.receive(wrap_data(7, b"x"), B, 1.0, WALL_NS) is not None, "B has its own budget"


def test_counters_count_past_any_cap():
    table = ForwardingTable(TOKEN)
    for _ in range(70_000):
        table.receive(b"x", EVE, 0.0, WALL_NS)
    assert table.drops["unregistered"] == 70_000


def test_idle_endpoints_expire_and_a_re_registered_link_flows_again():
    table = ForwardingTable(TOKEN, idle_s=10.0)
    registered(table)
    assert table.tick(5.0) == []
    assert table.tick(11.0) == [7] and table.status()["links"] == []
    assert table.receive(wrap_data(7, b"x"), A, 11.1, WALL_NS) is None
    assert table.receive(hello(1, t_ns=WALL_NS + 10), A, 11.2, WALL_NS) is not None
    assert table.receive(hello(2, t_ns=WALL_NS + 11), B, 11.2, WALL_NS) is not None
    assert table.receive(wrap_data(7, b"x"), A, 11.3, WALL_NS) == (B, wrap_data(7, b"x"))


def test_a_probe_gets_its_own_echo_back_the_same_size_and_nobody_else_does():
    table = ForwardingTable(TOKEN)
    assert table.receive(hello(0, 99, kind=KIND_PROBE), A, 0.0, WALL_NS) is not None
    echo = encode_echo(99, 5, 123)
    assert table.receive(echo, A, 0.1, WALL_NS) == (A, echo)
    assert decode_echo(echo) == (99, 5, 123)
    assert table.receive(echo, EVE, 0.1, WALL_NS) is None
    assert table.receive(hello(2, 99, t_ns=WALL_NS + 1), B, 0.1, WALL_NS) is None
    registered(table)
    assert table.receive(encode_echo(7, 1, 1), A, 0.2, WALL_NS) is None, "sites get no echo"


def test_both_sites_derive_the_same_link_id_and_different_links_differ():
    assert link_id_for(1, 2, "abc") == link_id_for(2, 1, "abc")
    assert len({link_id_for(1, 2, "abc"), link_id_for(1, 3, "abc"), link_id_for(1, 2, "abd")}) == 3


@pytest.mark.parametrize("bad", ["127.0.0.1:9000", "udp://host", "udp://:9000", "udp://h:0",
                                 "udp://h:70000", "udp://h:x"])
def test_a_mirror_url_that_is_not_udp_host_port_is_refused(bad):
    with pytest.raises(ValueError):
        parse_udp_url(bad)
    assert parse_udp_url("udp://[::1]:9000") == ("::1", 9000)
