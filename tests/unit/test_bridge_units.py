"""Pure parts of the peer bridge against hand-computed values: link statistics (RFC 3550
jitter, loss, reordering, RTT smoothing), the frame codec, the handshake rules, the
backoff, the garbage meter and the link emulator's impairment draws."""

from __future__ import annotations

import asyncio
import math
import random
import statistics
import struct

import pytest

from cohaptic.bridge.bridge import BridgeConfigError, GarbageMeter, backoff_delay_s, \
    next_horizon_s, peer_url
from cohaptic.bridge.emulation import (NETWORK_PROFILES, LinkEmulator, LinkImpairment,
                                     impairment_for)
from cohaptic.bridge.frames import HEADER_SIZE, PACKET_FRAME_SIZE, decode_packet_frame, \
    encode_packet_frame
from cohaptic.bridge.handshake import Refusal, check_accept, check_hello, encode_hello, \
    parse_control
from cohaptic.bridge.link_stats import LinkStats
from cohaptic.engine import load_session
from cohaptic.engine.errors import PacketError
from cohaptic.engine.packet import PACKET_SIZE, PeerPacket


# --------------------------------------------------------------------------- link stats
def _stats_after_sequence() -> LinkStats:
    st = LinkStats(window_s=1.0)
    # (seq, sender time S, arrival time R): 3 overtaken by 4, a duplicate of 4, 5-6 lost.
    for seq, s, r in [(1, 0.000, 0.050), (2, 0.008, 0.060), (4, 0.024, 0.074),
                      (3, 0.016, 0.080), (4, 0.024, 0.090), (7, 0.048, 0.098)]:
        st.on_frame(seq, s, r)
    return st


def test_rfc3550_jitter_by_hand():
    # D = (R_i - R_{i-1}) - (S_i - S_{i-1}) in arrival order, J += (|D| - J)/16:
    j = 0.0
    for d in (0.002, -0.002, 0.014, -0.014):   # duplicate skipped
        j += (abs(d) - j) / 16
    assert j == pytest.approx(0.001908172607421875, abs=1e-15)
    assert _stats_after_sequence().jitter_s == pytest.approx(j, abs=1e-12)


def test_loss_reordering_duplicates_by_hand():
    st = _stats_after_sequence()
    assert (st.expected, st.received, st.lost) == (7, 5, 2)
    assert st.loss == pytest.approx(2 / 7)
    assert st.reordered == 1 and st.duplicates == 1


def test_receive_rate_window():
    st = _stats_after_sequence()
    assert st.rx_hz(0.5) == pytest.approx(6.0)       # all six arrivals in the last second
    assert st.rx_hz(1.075) == pytest.approx(3.0)     # 0.080, 0.090, 0.098 remain
    assert st.rx_hz(5.0) == 0.0                      # a silent link decays to zero


def test_rtt_smoothing_and_insane_samples():
    st = LinkStats()
    assert st.on_rtt(0.1) and st.on_rtt(0.2)
    assert st.srtt_s == pytest.approx(0.1 + 0.1 / 8)              # RFC 6298, alpha 1/8
    assert st.one_way_delay_s == pytest.approx(0.05 + 0.05 / 32)  # RTT/2, alpha 1/32
    for bad in (-0.01, math.nan, math.inf, 20.0):
        assert not st.on_rtt(bad)
    assert st.rejected_rtt == 4 and st.rtt_samples == 2 and st.rtt_min_s == 0.1


def test_summary_before_anything_is_measured():
    s = LinkStats().summary(0.0)
    assert s["rtt_s"] is None and s["jitter_s"] is None and s["loss"] == 0.0


# --------------------------------------------------------------------------- frames
def _packet_bytes(site_id: int = 1) -> bytes:
    return PeerPacket(site_id=site_id, seq=3, send_time_s=0.1, hip_pos=(0.0, 0.01, 0.0),
                      hip_vel=(0.0, 0.0, 0.0), copy_pos=(0.01, 0.0, 0.0),
                      copy_vel=(0.0, 0.0, 0.0)).to_bytes()


def test_frame_round_trip():
    frame = encode_packet_frame(42, 12.5, 11.0, 0.003, _packet_bytes())
    assert len(frame) == PACKET_FRAME_SIZE == HEADER_SIZE + PACKET_SIZE
    header, payload = decode_packet_frame(frame)
    assert (header.seq, header.send_time_s, header.echo_time_s, header.echo_hold_s) == \
        (42, 12.5, 11.0, 0.003)
    assert PeerPacket.from_bytes(payload).copy_pos == (0.01, 0.0, 0.0)


@pytest.mark.parametrize("mutate, reason", [
    (lambda f: f[:-1], "size"),
    (lambda f: f + b"x", "size"),
    (lambda f: b"\x07" + f[1:], "kind"),
    (lambda f: f[:1] + b"\x09" + f[2:], "version"),
    (lambda f: f[:12] + struct.pack("<d", math.nan) + f[20:], "non_finite"),
    (lambda f: f[:28] + struct.pack("<d", -1.0) + f[36:], "range"),
])
def test_bad_frames_are_named(mutate, reason):
    frame = encode_packet_frame(1, 1.0, -1.0, 0.0, _packet_bytes())
    with pytest.raises(PacketError) as err:
        decode_packet_frame(mutate(frame))
    assert err.value.reason == reason


# --------------------------------------------------------------------------- handshake
SESSION = load_session("three-user")
FP = SESSION.fingerprint()


def _hello(**over):
    msg = parse_control(encode_hello(1, FP, "secret", "three-user"), 4096)
    msg.update(over)
    return msg


def _check(msg, my_site=2):
    return check_hello(msg, my_site=my_site, peers=SESSION.peers(my_site), fingerprint=FP,
                       token="secret")


def test_good_hello_is_accepted():
    assert _check(_hello()).site_id == 1


@pytest.mark.parametrize("over, reason", [
    ({"token": "secreT"}, "token"),
    ({"token": "wrong", "session": "0" * 16}, "token"),   # token first: reveal nothing
    ({"protocol": 2}, "protocol"),
    ({"session": "0" * 16}, "fingerprint"),
    ({"site": 9}, "site"),
    ({"site": 3}, "dialing_rule"),                          # 3 > 2: site 2 dials site 3
    ({"site": "1"}, "malformed"),
    ({"token": 5}, "malformed"),
    ({"type": "accept"}, "malformed"),
])
def test_hello_refusals(over, reason):
    with pytest.raises(Refusal) as err:
        _check(_hello(**over))
    assert err.value.reason == reason


def test_fingerprint_refusal_names_both_fingerprints():
    other = SESSION.with_scheme("predictive").fingerprint()
    with pytest.raises(Refusal) as err:
        _check(_hello(session=other))
    assert FP in err.value.detail and other in err.value.detail


@pytest.mark.parametrize("text", ["not json", "[1, 2]", '{"type": 3}', b"\x00binary",
                                  '{"type": "hello", "pad": "' + "x" * 5000 + '"}'])
def test_malformed_control_frames(text):
    with pytest.raises(Refusal) as err:
        parse_control(text, 4096)
    assert err.value.reason == "malformed"


def test_accept_and_refuse_at_the_dialer():
    check_accept({"type": "accept", "protocol": 1, "site": 2, "session": FP},
                 expected_site=2, fingerprint=FP)
    with pytest.raises(Refusal) as err:
        check_accept({"type": "accept", "protocol": 1, "site": 3, "session": FP},
                     expected_site=2, fingerprint=FP)
    assert err.value.reason == "site"
    with pytest.raises(Refusal) as err:
        check_accept({"type": "refuse", "reason": "token", "detail": "wrong session token"},
                     expected_site=2, fingerprint=FP)
    assert err.value.reason == "token" and "site 2" in str(err.value)


# --------------------------------------------------------------------------- bridge rules
def test_backoff_doubles_from_0_2_s_and_caps_at_5_s():
    rng = random.Random(1)
    for attempt, base in enumerate([0.2, 0.4, 0.8, 1.6, 3.2, 5.0, 5.0]):
        draws = [backoff_delay_s(attempt, rng) for _ in range(200)]
        assert min(draws) >= 0.8 * base - 1e-12
        assert max(draws) <= min(5.0, 1.2 * base) + 1e-12
        assert statistics.pstdev(draws) > 0.0           # jittered, not lockstep
    assert backoff_delay_s(10_000, rng) <= 5.0


def test_garbage_meter_leaks():
    g = GarbageMeter(limit=10, leak_per_s=1.0)
    assert not any(g.bad(0.0) for _ in range(10))
    assert g.bad(0.0)                                   # the 11th at once: too much
    g = GarbageMeter(limit=10, leak_per_s=1.0)
    assert not any(g.bad(1.5 * k) for k in range(1000))  # a slow trickle is only counted


def test_a_peer_address_gets_the_peer_path_and_a_non_websocket_scheme_is_refused():
    assert peer_url("ws://127.0.0.1:8002") == "ws://127.0.0.1:8002/ws/peer"
    assert peer_url("ws://h:1/ws/peer/") == "ws://h:1/ws/peer"
    with pytest.raises(BridgeConfigError):
        peer_url("http://h:1")


# --------------------------------------------------------------------------- emulation
def test_impairments_from_session_and_profiles():
    assert impairment_for(SESSION, 1, 2).one_way_delay_s == 0.088
    assert impairment_for(SESSION, 3, 1).one_way_delay_s == 0.040
    br = impairment_for(SESSION, 1, 2, "bristol")
    assert br.one_way_delay_s == pytest.approx(0.0143 / 2) and br.jitter_s == 0.00034
    assert set(NETWORK_PROFILES) == {"bristol", "amsterdam", "north-carolina", "lan"}
    with pytest.raises(ValueError, match="unknown network profile"):
        impairment_for(SESSION, 1, 2, "mars")


def _plans(imp: LinkImpairment, n: int, seed: int = 7) -> list[list[float]]:
    em = LinkEmulator(imp, lambda f: None, rng=random.Random(seed))
    return [em.plan() for _ in range(n)]


def test_plain_delay_is_exact():
    assert all(p == [0.056] for p in _plans(LinkImpairment(0.056), 100))


def test_jitter_statistics_and_truncation():
    delays = [p[0] for p in _plans(LinkImpairment(0.040, jitter_s=0.005), 20_000)]
    assert statistics.fmean(delays) == pytest.approx(0.040, abs=2e-4)
    assert statistics.pstdev(delays) == pytest.approx(0.005, rel=0.03)
    tiny = [p[0] for p in _plans(LinkImpairment(0.001, jitter_s=0.01), 5000)]
    assert min(tiny) == 0.0 and all(d >= 0.0 for d in tiny)   # never before it was sent


def test_bernoulli_and_gilbert_loss():
    n = 40_000
    lost = sum(1 for p in _plans(LinkImpairment(0.01, loss=0.1), n) if not p)
    assert lost / n == pytest.approx(0.1, abs=0.01)
    fates = [not p for p in _plans(LinkImpairment(0.01, loss=0.1, loss_model="gilbert",
                                                  mean_burst_packets=4.0), n)]
    assert sum(fates) / n == pytest.approx(0.1, abs=0.02)
    bursts, run = [], 0
    for f in fates:
        if f:
            run += 1
        elif run:
            bursts.append(run)
            run = 0
    assert statistics.fmean(bursts) == pytest.approx(4.0, rel=0.1)


def test_the_emulator_duplicates_the_asked_fraction_one_period_apart():
    plans = _plans(LinkImpairment(0.01, duplicate=0.2), 20_000)
    dups = [p for p in plans if len(p) == 2]
    assert len(dups) / len(plans) == pytest.approx(0.2, abs=0.01)
    assert all(p[1] - p[0] == pytest.approx(1e-3) for p in dups)


def test_emulator_releases_in_due_order_and_drops_after_close():
    imp = LinkImpairment(0.010, jitter_s=0.005)
    expected = [p[0] for p in _plans(imp, 30, seed=3)]

    async def run() -> tuple[list[bytes], LinkEmulator, list[float]]:
        out: list[bytes] = []
        loop = asyncio.get_running_loop()
        em = LinkEmulator(imp, out.append, rng=random.Random(3))
        submitted_between = [loop.time()]    # frame k is submitted between entries k and k+1
        for k in range(30):
            em.submit(bytes([k]))          # returns at once: nothing awaited
            submitted_between.append(loop.time())
        assert out == [] and em.in_flight == 30
        await asyncio.sleep(max(expected) + 0.2)
        em.close()
        em.submit(b"late")
        await asyncio.sleep(0.05)
        return out, em, submitted_between

    out, em, between = asyncio.run(run())
    released = [f[0] for f in out]
    assert sorted(released) == list(range(30)) and released != list(range(30))  # reordered
    # in order of due time: a frame due surely earlier than another leaves first, however
    # long this process was held between two submissions on a loaded machine
    earliest = [between[k] + expected[k] for k in range(30)]
    latest = [between[k + 1] + expected[k] for k in range(30)]
    assert all(earliest[a] <= latest[b] for a, b in zip(released, released[1:]))
    assert em.released == 30 and em.in_flight == 0


def test_rtt_median_ignores_a_spike():
    st = LinkStats()
    for rtt in (0.080, 0.081, 0.500, 0.079, 0.080):
        st.on_rtt(rtt)
    assert st.rtt_median_s == 0.080
    st.on_rtt(0.082)
    assert st.rtt_median_s == pytest.approx(0.0805)   # even count: mean of the middle two


def test_rtt_low_percentile_ignores_a_stall_burst():
    st = LinkStats()
    for _ in range(40):
        st.on_rtt(0.080)
    for k in range(1, 81):            # a stall: 80 samples late by up to 0.8 s
        st.on_rtt(0.080 + 0.01 * k)
    assert st.rtt_median_s > 0.2 and st.rtt_low_s == 0.080


def test_horizon_slews_toward_the_measured_delay_and_is_clamped():
    # 5 ms/s: from 88 ms toward 91 ms in 0.1 s steps, 0.5 ms per step, then it stays
    h, seen = 0.088, []
    for _ in range(8):
        h = next_horizon_s(h, 0.091, 0.1)
        seen.append(round(h * 1e3, 9))
    assert seen == [88.5, 89.0, 89.5, 90.0, 90.5, 91.0, 91.0, 91.0]
    assert next_horizon_s(0.088, 20.0, 0.1) == pytest.approx(0.0885)  # a stall's burst
    assert next_horizon_s(0.999, 20.0, 1.0) == 1.0                    # never beyond 1 s
    assert next_horizon_s(0.001, -5.0, 1.0) == 0.0                    # never negative
    for bad in ((math.nan, 0.05, 0.1), (0.05, math.nan, 0.1), (0.05, 0.06, math.nan)):
        with pytest.raises(ValueError):                                # never a NaN step
            next_horizon_s(*bad)


def test_rtt_percentiles_nearest_rank():
    st = LinkStats()
    assert st.rtt_percentiles_s() == {}
    for k in range(1, 101):            # 1..100 ms
        st.on_rtt(k / 1000)
    p = st.rtt_percentiles_s((50.0, 99.0))
    assert p == {"p50": 0.050, "p99": 0.099, "max": 0.100, "n": 100}
