"""The robust presets keep what docs/analysis.md states: stable by the linear model at every
packet delay of their range, for hands on the set's grid and off it, and stable in the
simulator (fast engine, no guard trip) with every hand of the set at both ends of the
default margin (176 ± 48 ms), and at 176 ms with 15 ms jitter and 5 % loss."""

from __future__ import annotations

import numpy as np
import pytest
from cohaptic.analysis.margins import (
    CHECKS,
    design_packets,
    with_packet_delays,
    worst_radius,
)
from cohaptic.analysis.robust import ARM_RANGE, Hand, with_hand
from cohaptic.engine import load_session
from cohaptic.engine.fast import run_batch

TT_MS = 8.0
# preset -> (lowest, highest stated round trip in ms of its longest link, hand set or None)
ROBUST = {"two-user-robust": (120.0, 232.0, ARM_RANGE)}
SIMULATED_ENDS_MS = (128.0, 224.0)     # 176 ms ± the default margin


def at_rtt(session, rtt_ms: float):
    n = design_packets(session)
    longest = max(n[(ln.a, ln.b)] + n[(ln.b, ln.a)] for ln in session.links)
    total = round(rtt_ms / TT_MS) - longest
    return with_packet_delays(session, total // 2, total - total // 2)


def off_grid_hands(hands, count: int = 6) -> list[Hand]:
    rng = np.random.default_rng(24)
    lo = np.array([hands.mass_kg[0], hands.damping_n_s_per_m[0], hands.stiffness_n_per_m[0]])
    hi = np.array([hands.mass_kg[1], hands.damping_n_s_per_m[1], hands.stiffness_n_per_m[1]])
    return [Hand(*(lo + (hi - lo) * u)) for u in rng.random((count, 3))]


@pytest.mark.parametrize("name", sorted(ROBUST))
def test_stable_by_the_model_at_every_delay_of_the_stated_range(name):
    s = load_session(name)
    lo, hi, _ = ROBUST[name]
    for rtt in np.arange(lo, hi + 1, TT_MS):
        assert worst_radius(at_rtt(s, rtt), CHECKS["all_users"]) < 1.0, rtt


@pytest.mark.parametrize("name", [n for n, v in sorted(ROBUST.items()) if v[2] is not None])
def test_stable_by_the_model_for_hands_on_and_off_the_grid(name):
    s = load_session(name)
    lo, hi, hands = ROBUST[name]
    for rtt in (lo, 176.0, hi):
        for hand in [*hands.hands(), *off_grid_hands(hands)]:
            held = with_hand(at_rtt(s, rtt), hand)
            assert worst_radius(held, ("forcing_user", "all_users")) < 1.0, (rtt, hand)


@pytest.mark.parametrize("name", sorted(ROBUST))
def test_simulator_stays_bounded_at_both_ends_with_every_hand(name):
    s = load_session(name)
    hands = ROBUST[name][2]
    for rtt in SIMULATED_ENDS_MS:
        for hand in (hands.hands() if hands else [None]):
            held = with_hand(at_rtt(s, rtt), hand)
            for scenario in ("push-together", "push-to-wall"):
                m = run_batch(held, scenario, seeds=[0], engine="fast")[0][0].metrics
                assert m.stable and m.peak_discrepancy_m < 0.02, (rtt, hand, scenario)


@pytest.mark.parametrize("name", sorted(ROBUST))
def test_simulator_at_176_ms_with_jitter_and_loss(name):
    s = load_session(name).with_channel(jitter_s=0.015, loss=0.05)
    for scenario in ("push-together", "push-to-wall"):
        m = run_batch(s, scenario, seeds=[0], engine="fast")[0][0].metrics
        assert m.stable, scenario
