"""The datagram transport's pure parts: per-connection keys (HKDF, ChaCha20-Poly1305), the
replay window, one link's seal/open with its refusal reasons, the offer in the handshake,
the auto transport's choice, and the sender's clamp inside the receivers' limits."""

from __future__ import annotations

import math

import pytest

from cohaptic.bridge.datagram import (FLAG_HEARS, FRAME_DATAGRAM_SIZE, HEADER, KIND_FRAME,
                                      PROBE_DATAGRAM_SIZE, TokenBucket, encode_header)
from cohaptic.bridge.frames import PACKET_FRAME_SIZE
from cohaptic.bridge.link_keys import (NONCE_BYTES, REPLAY_WINDOW, InvalidTag, ReplayWindow,
                                       derive_link_keys)
from cohaptic.bridge.transport_choice import (FALLBACK_AFTER_S, OfferError, TransportChoice,
                                              UdpOffer, offer_doc, parse_offer,
                                              transport_refusal)
from cohaptic.bridge.udp_link import UdpLink
from cohaptic.engine import load_session
from cohaptic.engine.limits import clamp_packet, limits_for, packet_violation, scaled_limits
from cohaptic.engine.packet import PeerPacket

SECRET = b"s" * 32
N1, N2 = b"\x01" * NONCE_BYTES, b"\x02" * NONCE_BYTES


def _pair(n1: bytes = N1, n2: bytes = N2, secret: bytes = SECRET):
    a = derive_link_keys(secret, dialer=1, acceptor=2, dialer_nonce=n1, acceptor_nonce=n2, me=1)
    b = derive_link_keys(secret, dialer=1, acceptor=2, dialer_nonce=n1, acceptor_nonce=n2, me=2)
    return a, b


def test_both_ends_derive_matching_keys_one_per_direction():
    a, b = _pair()
    assert a.send_key == b.recv_key and a.recv_key == b.send_key
    assert a.send_key != a.recv_key
    sealed = a.seal(7, b"hello", b"aad")
    assert b.open(7, sealed, b"aad") == b"hello"
    with pytest.raises(InvalidTag):            # the sender's own receive key does not open it
        a.open(7, sealed, b"aad")


def test_a_new_nonce_a_new_secret_or_another_counter_or_aad_does_not_open():
    a, _ = _pair()
    sealed = a.seal(1, b"x" * 40, b"h")
    for other in (_pair(n1=b"\x03" * NONCE_BYTES)[1], _pair(n2=b"\x04" * NONCE_BYTES)[1],
                  _pair(secret=b"t" * 32)[1]):
        with pytest.raises(InvalidTag):        # a restarted site draws new nonces: new keys
            other.open(1, sealed, b"h")
    _, b = _pair()
    with pytest.raises(InvalidTag):
        b.open(2, sealed, b"h")
    with pytest.raises(InvalidTag):
        b.open(1, sealed, b"H")
    flipped = bytes([sealed[0] ^ 1]) + sealed[1:]
    with pytest.raises(InvalidTag):
        b.open(1, flipped, b"h")


def test_key_derivation_refuses_a_site_that_is_not_an_end_or_short_nonces():
    with pytest.raises(ValueError):
        derive_link_keys(SECRET, dialer=1, acceptor=2, dialer_nonce=N1, acceptor_nonce=N2, me=3)
    with pytest.raises(ValueError):
        derive_link_keys(SECRET, dialer=1, acceptor=2, dialer_nonce=b"x", acceptor_nonce=N2, me=1)


def test_replay_window_takes_each_counter_once_and_refuses_the_too_old():
    w = ReplayWindow(8)
    assert not w.take(0)
    assert [w.take(c) for c in (1, 3, 2, 3, 1)] == [True, True, True, False, False]
    assert w.take(20) and w.highest == 20
    assert not w.take(12)                      # 8 behind the highest: too old to tell
    assert w.take(13) and not w.take(13)       # 7 behind: inside, once
    assert w.take(100) and not w.take(13) and w.take(99) and w.take(93) and not w.take(92)


def test_replay_window_matches_a_set_on_a_shuffled_stream():
    import random

    rng = random.Random(3)
    w, seen = ReplayWindow(REPLAY_WINDOW), set()
    stream = [c for c in range(1, 3000) for _ in range(rng.choice((1, 1, 2)))]
    for k in range(len(stream) - 1):           # local swaps: reordering within the window
        if rng.random() < 0.3:
            stream[k], stream[k + 1] = stream[k + 1], stream[k]
    for c in stream:
        assert w.take(c) == (c not in seen)
        seen.add(c)


def test_token_bucket_gives_the_burst_then_the_rate():
    b = TokenBucket(8.0, 5.0)
    assert sum(b.take(0.0) for _ in range(20)) == 5
    assert sum(b.take(1.0) for _ in range(20)) == 5      # refilled to the burst, not beyond
    assert sum(b.take(1.0 + 0.125 * k) for k in range(1, 9)) == 8   # then one per 1/8 s


def _links(mode: str = "auto") -> tuple[UdpLink, UdpLink]:
    a, b = _pair()
    one = UdpLink(a, site_id=1, peer_id=2, mode=mode, peer_addr=("127.0.0.1", 2), rate_per_s=1e6)
    two = UdpLink(b, site_id=2, peer_id=1, mode=mode, peer_addr=("127.0.0.1", 1), rate_per_s=1e6)
    return one, two


def test_a_sealed_frame_is_opened_once_and_each_refusal_has_its_reason():
    one, two = _links()
    frame = bytes(range(256))[:PACKET_FRAME_SIZE]
    d = one.seal_frame(frame)
    assert len(d) == FRAME_DATAGRAM_SIZE
    assert two.receive(d, 0.0) == ("frame", frame)
    assert two.receive(d, 0.0) == ("reject", "udp_replay")
    assert two.receive(d[:-1], 0.0) == ("reject", "udp_size")
    forged = encode_header(KIND_FRAME, 1, 99) + b"\0" * (FRAME_DATAGRAM_SIZE - HEADER.size)
    assert two.receive(forged, 0.0) == ("reject", "udp_auth")
    assert two.receive(one.seal_frame(frame), 0.0)[0] == "frame"   # a forgery spent nothing
    wrong_site = bytearray(one.seal_frame(frame))
    wrong_site[2] = 9
    assert two.receive(bytes(wrong_site), 0.0) == ("reject", "udp_auth")
    assert one.receive(one.seal_frame(frame), 0.0) == ("reject", "udp_auth")   # its own


def test_a_peer_over_its_budget_is_refused_as_rate():
    a, b = _pair()
    one = UdpLink(a, site_id=1, peer_id=2, mode="udp", peer_addr=("h", 2), rate_per_s=10.0)
    two = UdpLink(b, site_id=2, peer_id=1, mode="udp", peer_addr=("h", 1), rate_per_s=10.0)
    frame = b"\0" * PACKET_FRAME_SIZE
    fates = [two.receive(one.seal_frame(frame), 0.0)[1] for _ in range(400)]
    assert fates.count("udp_rate") == 400 - 250        # the burst, then nothing at t = 0


def test_probes_carry_whether_the_sender_hears_the_peer():
    one, two = _links()
    assert not one.choice.hearing(0.0)
    seal = one._seal                          # a probe sealed without a socket
    from cohaptic.bridge.datagram import KIND_PROBE, PROBE
    probe = seal(KIND_PROBE, PROBE.pack(FLAG_HEARS))
    assert len(probe) == PROBE_DATAGRAM_SIZE
    assert two.receive(probe, 5.0) == ("probe", FLAG_HEARS)
    assert two.choice.peer_hears and two.choice.hearing(5.0) and two.flags(5.0) == FLAG_HEARS


def test_auto_uses_datagrams_only_both_ways_and_falls_back_after_a_second():
    c = TransportChoice("auto", 2, has_path=True)
    assert c.current(0.0) == "ws" and "yet" in c.reason(0.0) and not c.observe(0.0)
    c.on_datagram(0.0)
    assert c.current(0.1) == "ws" and "does not hear" in c.reason(0.1)
    c.on_peer_flag(True)
    assert c.current(0.2) == "udp" and c.reason(0.2) == "datagrams arrive both ways"
    assert c.observe(0.2) and not c.observe(0.3)
    assert c.current(FALLBACK_AFTER_S) == "udp"
    t = FALLBACK_AFTER_S + 0.01
    assert c.current(t) == "ws" and "for 1.0 s" in c.reason(t) and c.observe(t)
    c.on_datagram(t)
    assert c.current(t) == "udp" and c.observe(t) and c.switches == 3


def test_udp_mode_never_falls_back_and_ws_mode_never_uses_datagrams():
    u = TransportChoice("udp", 2, has_path=True)
    assert u.current(100.0) == "udp"
    w = TransportChoice("auto", 2, has_path=False)
    w.on_datagram(0.0)
    w.on_peer_flag(True)
    assert w.current(0.0) == "ws" and "offers no datagrams" in w.reason(0.0)


def test_offers_parse_and_the_impossible_pairings_are_refused():
    offer = UdpOffer(9001, N1, "udp")
    assert parse_offer({"udp": offer_doc(offer)}) == offer
    assert parse_offer({}) is None
    for bad in ({"udp": 1}, {"udp": {"port": 0, "nonce": N1.hex(), "transport": "udp"}},
                {"udp": {"port": 9, "nonce": "zz" * NONCE_BYTES, "transport": "udp"}},
                {"udp": {"port": 9, "nonce": N1.hex(), "transport": "ws"}},
                {"udp": {"port": True, "nonce": N1.hex(), "transport": "auto"}}):
        with pytest.raises(OfferError):
            parse_offer(bad)
    assert transport_refusal("udp", None, 2) is not None
    assert transport_refusal("ws", offer, 2) is not None
    assert transport_refusal("auto", None, 2) is None
    assert transport_refusal("ws", UdpOffer(9001, N1, "auto"), 2) is None
    assert transport_refusal("udp", UdpOffer(9001, N1, "auto"), 2) is None


def _packet(**kw) -> PeerPacket:
    base = dict(site_id=2, seq=1, send_time_s=0.0, hip_pos=(0.0, 0.1, 0.0), hip_vel=(0.0, 0.0, 0.0),
                copy_pos=(0.0, 0.0, 0.0), copy_vel=(0.0, 0.0, 0.0))
    base.update(kw)
    return PeerPacket(**base)


def test_clamp_packet_leaves_a_plausible_packet_alone_and_brings_any_other_inside():
    lim = limits_for(load_session("two-user-prediction"))
    ok = _packet()
    assert clamp_packet(ok, lim) is ok
    wild = _packet(copy_pos=(3.0, -2.0, 0.1), hip_pos=(9.0, 0.0, 0.0), copy_vel=(30.0, 40.0, 0.0),
                   hip_vel=(0.0, math.inf, 0.0), interaction_force=(0.0, 1e4, 0.0),
                   user_force=(-500.0, 0.0, 0.0))
    assert packet_violation(wild, lim) is not None
    c = clamp_packet(wild, lim)
    assert packet_violation(c, lim) is None
    assert c.copy_pos == (lim.workspace_max_m[0], lim.workspace_min_m[1], 0.1)
    assert math.isclose(math.hypot(*c.copy_vel), lim.max_speed_m_per_s, rel_tol=1e-6)
    assert c.copy_vel[1] / c.copy_vel[0] == pytest.approx(40.0 / 30.0)   # direction kept
    assert c.hip_vel == (0.0, 0.0, 0.0)
    assert c.seq == wild.seq and c.site_id == wild.site_id


def test_ten_times_the_limits_separates_divergence_from_nonsense():
    lim = limits_for(load_session("two-user-prediction"))
    far = scaled_limits(lim, 10.0)
    diverged = _packet(copy_pos=(1.0, 0.0, 0.0), copy_vel=(8.0, 0.0, 0.0))
    assert packet_violation(diverged, lim) is not None
    assert packet_violation(diverged, far) is None
    assert packet_violation(_packet(copy_pos=(1e9, 0.0, 0.0)), far) is not None


def test_the_cli_knows_the_sessions_transports():
    from cohaptic.commands import site
    from cohaptic.engine.session import TRANSPORTS

    assert site.TRANSPORTS == TRANSPORTS
    assert site.transport_setting(None, {"COHAPTIC_TRANSPORT": "ws"}) == "ws"
    assert site.transport_setting("udp", {"COHAPTIC_TRANSPORT": "ws"}) == "udp"
    assert site.transport_setting(None, {}) is None


def test_the_session_names_its_transport_outside_the_fingerprint():
    from cohaptic.engine import parse_session
    from cohaptic.engine.errors import SessionError

    base = load_session("two-user-prediction")
    assert base.transport == "auto" and "network" not in base.to_dict()
    doc = base.to_dict()
    doc["network"] = {"transport": "udp"}
    s = parse_session(doc)
    assert s.transport == "udp" and parse_session(s.to_dict()).transport == "udp"
    assert s.fingerprint() == base.fingerprint()          # each site chooses; not agreed
    for bad in ({"transport": "tcp"}, {"transport": "udp", "port": 1}, "udp"):
        doc["network"] = bad
        with pytest.raises(SessionError):
            parse_session(doc)
