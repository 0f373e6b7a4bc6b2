"""Delay margins and the robust set checked against the linear model itself: the margin's
edge is stable just inside and unstable just outside; the robust set covers every packet
delay of its range once; bad ranges are one line naming the value."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from cohaptic.analysis.margins import (
    CHECKS,
    delay_margin,
    design_packets,
    with_packet_delays,
    worst_radius,
)
from cohaptic.analysis.optimize import default_design
from cohaptic.analysis.robust import (
    ARM_RANGE,
    Condition,
    delay_shifts,
    free_design,
    hand_set,
    parse_hand_set,
    robust_radii,
    with_hand,
)
from cohaptic.engine import load_session
from cohaptic.engine.errors import CohapticError

TT_MS = 8.0


def at_rtt(session, rtt_ms: float):
    """``session`` with its longest link at ``rtt_ms`` (every link shifted alike; the
    reverse direction takes the odd packet, as the margin's refinement does)."""
    n = design_packets(session)
    longest = max(n[(ln.a, ln.b)] + n[(ln.b, ln.a)] for ln in session.links)
    total = round(rtt_ms / TT_MS) - longest
    return with_packet_delays(session, total // 2, total - total // 2)


@pytest.mark.parametrize("preset, check, expected", [
    ("two-user-prediction", "thesis", (16, 184)),
    ("two-user-prediction", "all_users", (16, 176)),
    ("two-user-ff-prediction", "thesis", (16, 256)),
    ("three-user", "thesis", (112, 216)),
])
def test_margin_edge_is_the_models_stability_edge(preset, check, expected):
    s = load_session(preset)
    m = delay_margin(s, check)
    assert (m.min_rtt_ms, m.max_rtt_ms) == expected
    assert m.min_open and not m.max_open      # down to one packet period: still stable
    inside = worst_radius(at_rtt(s, m.max_rtt_ms), CHECKS[check])
    outside = worst_radius(at_rtt(s, m.max_rtt_ms + TT_MS), CHECKS[check])
    assert inside < 1.0 <= outside
    for rtt in np.arange(m.min_rtt_ms, m.max_rtt_ms + 1, TT_MS):   # the whole range
        assert worst_radius(at_rtt(s, rtt), CHECKS[check]) < 1.0, rtt


def test_a_design_unstable_at_its_own_delay_has_no_margin():
    m = delay_margin(load_session("two-user-no-prediction"), "all_users")
    assert m.min_rtt_ms is None and m.max_rtt_ms is None and m.design_radius >= 1.0
    assert m.text() == "unstable at its own delay"


def test_delay_set_covers_every_packet_delay_of_the_range_once():
    s = load_session("two-user-prediction")
    shifts = delay_shifts(s, 48.0, jitter_ms=5.0)
    totals = [sf + sr for sf, sr in shifts]
    up = int(np.ceil((48 + 2 * np.sqrt(2) * 5) / TT_MS))
    assert totals == list(range(-6, up + 1))
    assert all(abs(sf - sr) <= 1 for sf, sr in shifts)


@pytest.mark.parametrize("margin, match", [
    (170.0, "larger than the delay"), (-1.0, "must be >= 0"), (float("nan"), "must be >= 0"),
])
def test_bad_margins_name_the_value(margin, match):
    with pytest.raises(CohapticError, match=match):
        delay_shifts(load_session("two-user-prediction"), margin)


@pytest.mark.parametrize("ranges, match", [
    (((1.0, 0.1), (0, 10), (0, 300)), "mass_kg range is inverted"),
    (((0.1, 1.0), (), (0, 300)), "damping_n_s_per_m must be"),
    (((0.0, 1.0), (0, 10), (0, 300)), "mass_kg must be > 0"),
    (((0.1, 1.0), (0, 10), (-5, 300)), "stiffness_n_per_m must be >= 0"),
])
def test_bad_hand_ranges_name_the_value(ranges, match):
    with pytest.raises(CohapticError, match=match):
        hand_set(*ranges)


def test_hand_set_file(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text("[hands]\nmass_kg = [0.2, 0.5]\ndamping_n_s_per_m = 3\n"
                 "stiffness_n_per_m = [0, 100]\nlevels = 3\n")
    hs = parse_hand_set(str(p))
    assert len(hs.hands()) == 3 * 1 * 3 and hs.name == "mine"
    assert parse_hand_set("arm-range") is ARM_RANGE and len(ARM_RANGE.hands()) == 8
    p.write_text("[hands]\nmass_kg = [0.2, 0.5]\n")
    with pytest.raises(CohapticError, match="damping_n_s_per_m missing"):
        parse_hand_set(str(p))


def test_robust_radii_are_the_models_at_each_condition():
    s = load_session("two-user-prediction")
    hand = ARM_RANGE.hands()[3]
    conds = [Condition(2, 3, None), Condition(-1, 0, hand)]
    r = robust_radii(s, conds)
    assert r[0, 0] == pytest.approx(worst_radius(with_packet_delays(s, 2, 3)))
    assert r[0, 1] == pytest.approx(worst_radius(with_packet_delays(s, 2, 3), ("all_users",)))
    held = with_hand(with_packet_delays(s, -1, 0), hand)
    assert r[1, 0] == pytest.approx(worst_radius(held, ("forcing_user",)))


def test_free_gains_are_design_variables():
    s = load_session("two-user-ff-prediction")
    d = free_design(s, default_design(s), ("kff", "kfb"))
    assert d.names[-2:] == ("kff", "kfb")
    y = d.read(s)
    y[-2:] = (0.25, 0.8)
    t = d.apply(s, y)
    assert (t.feedforward_gain, t.feedback_gain) == (0.25, 0.8)
    with pytest.raises(CohapticError, match="sends no feedforward"):
        free_design(load_session("two-user-prediction"), default_design(s), ("kff",))


def test_hands_change_the_model_only_where_a_user_is_coupled():
    s = load_session("two-user-prediction")
    held = with_hand(s, ARM_RANGE.hands()[-1])   # 1 kg, 10 N·s/m, 300 N/m
    assert worst_radius(held, ("no_user",)) == pytest.approx(worst_radius(s, ("no_user",)))
    assert worst_radius(held, ("forcing_user",)) != pytest.approx(worst_radius(s, ("forcing_user",)))
    assert dataclasses.replace(held.site(1)).hand_stiffness_n_per_m == 300.0


def test_weighted_method_scores_the_weighted_sum_and_free_gains_are_searched():
    from cohaptic.analysis.robust import robust_optimize

    s = load_session("two-user-ff-prediction")
    d = free_design(s, default_design(s), ("kff", "kfb"))
    r = robust_optimize(s, design=d, method="weighted", weights=(1.0, 2.0, 0.5), maxiter=1,
                        rounds=1)
    ev = r.evaluation
    want = sum(ev[e]["f1"] + 2.0 * ev[e]["f2"] + 0.5 * ev[e]["f3"] for e in ("free", "contact"))
    assert r.objective == pytest.approx(want)
    assert r.method == "robust weighted" and r.names[-2:] == ("kff", "kfb")
    assert (r.session.feedforward_gain, r.session.feedback_gain) == tuple(r.gains[-2:])
