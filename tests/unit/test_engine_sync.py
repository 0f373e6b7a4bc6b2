"""Synchronisation parts of the engine: packets, the receiver, the channel model."""

from __future__ import annotations

import dataclasses
import random

import numpy as np
import pytest

from cohaptic.engine import PacketError, load_session
from cohaptic.engine.channel import Channel
from cohaptic.engine.packet import PACKET_SIZE, PeerPacket
from cohaptic.engine.peer import PeerLink
from cohaptic.engine.session import ChannelConfig

Z = (0.0, 0.0, 0.0)


def pkt(seq: int, y: float = 0.0, vy: float = 0.0, site: int = 2) -> PeerPacket:
    return PeerPacket(site, seq, 0.008 * seq, (0.0, y, 0.0), (0.0, vy, 0.0), (0.0, y, 0.0),
                      (0.0, vy, 0.0), interaction_force=(0.1, 0.2, 0.3), contact=True,
                      echo_time_s=0.5, echo_hold_s=0.002)


def test_packet_round_trips_through_bytes():
    p = pkt(7, 0.01, -0.2)
    data = p.to_bytes()
    assert len(data) == PACKET_SIZE
    assert PeerPacket.from_bytes(data) == p


@pytest.mark.parametrize("mutate, reason", [
    (lambda b: b[:-1], "size"),
    (lambda b: b + b"\0", "size"),
    (lambda b: b"XXXX" + b[4:], "magic"),
    (lambda b: b[:4] + bytes([99]) + b[5:], "version"),
    (lambda b: b[:-8] + np.float64(np.nan).tobytes(), "non_finite"),
    (lambda b: b[:12] + np.float64(np.inf).tobytes() + b[20:], "non_finite"),
])
def test_bad_packets_are_rejected_with_a_countable_reason(mutate, reason):
    with pytest.raises(PacketError) as info:
        PeerPacket.from_bytes(mutate(pkt(1).to_bytes()))
    assert info.value.reason == reason


def test_receiver_keeps_the_newest_packet_and_counts_the_rest():
    link = PeerLink(2, 0.008)
    assert link.accept(pkt(1, 0.01), 0.0)
    assert link.accept(pkt(3, 0.03), 0.01)           # seq 2 lost
    assert not link.accept(pkt(2, 0.02), 0.011)      # late: older than what we hold
    assert not link.accept(pkt(3, 0.03), 0.012)      # duplicate
    assert link.copy_pos[1] == 0.03
    assert (link.lost, link.stale, link.duplicates, link.accepted) == (1, 1, 1, 2)


def test_overdue_packets_are_extrapolated_along_their_velocity_and_capped():
    link = PeerLink(2, 0.008, max_extrapolation_s=0.05)
    link.seed(pkt(1, 0.0, 0.5), 0.0)
    link.refresh(0.008, 0.001)                       # on time: held as received
    assert link.copy_pos[1] == 0.0 and not link.extrapolating
    link.refresh(0.020, 0.001)                       # 12 ms old: 4 ms overdue
    assert link.extrapolating
    assert link.copy_pos[1] == pytest.approx(0.5 * 0.012)
    link.refresh(0.200, 0.001)                       # capped at 50 ms past its period
    assert link.copy_pos[1] == pytest.approx(0.5 * 0.05)


def test_silent_link_fades_out_smoothly_and_back_in():
    dt = 0.001
    link = PeerLink(2, 0.008, silent_after_s=0.25, fade_s=0.5)
    link.seed(pkt(1), 0.0)
    weights, t = [], 0.0
    for _ in range(1500):                            # no packets: silent after 0.25 s
        t += dt
        link.refresh(t, dt)
        weights.append(link.weight)
    w = np.array(weights)
    assert w[200] == 1.0 and w[-1] == 0.0
    assert np.all(np.diff(w) <= 0)                   # monotone fade out
    assert np.abs(np.diff(w)).max() <= 1.5 * dt / 0.5 + 1e-12   # no jump: smoothstep slope ≤ 1.5
    seq = 2
    back = []
    for k in range(800):                             # packets return
        t += dt
        if k % 8 == 0:
            link.accept(pkt(seq), t)
            seq += 1
        link.refresh(t, dt)
        back.append(link.weight)
    b = np.array(back)
    assert b[-1] == 1.0 and np.all(np.diff(b) >= 0)
    assert np.abs(np.diff(b)).max() <= 1.5 * dt / 0.5 + 1e-12


def channel(**kw) -> Channel:
    cfg = ChannelConfig(one_way_delay_s=0.088, **kw)
    return Channel(cfg, 0.001, random.Random(1))


def test_clean_channel_delays_by_the_one_way_delay():
    ch = channel()
    assert [ch.transmit(k) for k in (0, 8, 16)] == [[88], [96], [104]]


def test_bernoulli_loss_rate():
    ch = channel(loss=0.1)
    lost = sum(not ch.transmit(k) for k in range(20000))
    assert lost / 20000 == pytest.approx(0.1, abs=0.01)


def test_gilbert_elliott_loss_rate_and_burst_length():
    ch = channel(loss=0.05, loss_model="gilbert", mean_burst_packets=4.0)
    lost = [not ch.transmit(k) for k in range(100000)]
    bursts, run = [], 0
    for x in lost:
        if x:
            run += 1
        elif run:
            bursts.append(run)
            run = 0
    assert sum(lost) / len(lost) == pytest.approx(0.05, abs=0.01)
    assert np.mean(bursts) == pytest.approx(4.0, rel=0.15)


def test_jitter_reorders_packets_around_the_nominal_delay():
    ch = channel(jitter_s=0.010)
    arrivals = [ch.transmit(8 * k)[0] for k in range(5000)]
    delays = np.array(arrivals) - 8 * np.arange(5000)
    assert np.mean(delays) == pytest.approx(88.5, abs=1.0)
    assert np.std(delays) == pytest.approx(10.0, rel=0.1)
    reordered = np.sum(np.diff(arrivals) < 0)
    assert reordered > 100                           # 10 ms of jitter vs 8 ms packets


def test_duplication():
    ch = channel(duplicate=0.2)
    out = [ch.transmit(k) for k in range(10000)]
    dup = sum(len(o) == 2 for o in out)
    assert dup / 10000 == pytest.approx(0.2, abs=0.02)
    assert all(o[1] == o[0] + 1 for o in out if len(o) == 2)


def test_session_channel_overrides_reach_both_directions():
    s = load_session("two-user-ff-prediction").with_channel(jitter_s=0.01, loss=0.05)
    ln = s.links[0]
    assert ln.forward.jitter_s == ln.reverse.jitter_s == 0.01
    assert dataclasses.replace(ln.forward, one_way_delay_s=0) == dataclasses.replace(
        ln.reverse, one_way_delay_s=0)


def test_sync_guard_trips_fast_on_a_runaway_copy_and_re_engages_later():
    dt = 0.001
    link = PeerLink(2, 0.008, guard_m=0.1, guard_hold_s=1.0, guard_fade_s=0.05)
    link.seed(pkt(1), 0.0)
    t, seq = 0.0, 2
    assert not link.check_guard(0.05, t)              # a few cm: normal operation
    assert link.check_guard(0.3, t)                   # 30 cm: synchronisation failed
    ramp_out = []
    for k in range(2000):
        t += dt
        if k % 8 == 0:
            link.accept(pkt(seq), t)                  # packets keep coming: not a silence
            seq += 1
        link.refresh(t, dt)
        ramp_out.append(link.weight)
        link.check_guard(0.05, t)
    w = np.array(ramp_out)
    assert w[55] == 0.0 and w[30] > 0.0               # out within the 50 ms guard fade
    assert w[990] == 0.0                              # held out for a second ...
    assert w[-1] == 1.0                               # ... then faded back in
    assert link.guard_trips == 1
