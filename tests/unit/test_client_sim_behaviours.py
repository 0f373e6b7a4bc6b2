"""Client behaviours: the engine's scenarios by name, and sine/reach/replay/script."""

from __future__ import annotations

import math

import pytest

from cohaptic.client_sim.behaviours import (BEHAVIOURS, BehaviourError, Reach, Sine, load_replay,
                                   load_script, make_behaviour, rest_position)
from cohaptic.engine.scenarios import SCENARIOS, make_behaviours
from cohaptic.engine.session import load_session
from cohaptic.engine.users import SimulatedHand


@pytest.fixture(scope="module")
def session():
    return load_session("two-user-prediction")


def test_scenario_names_are_the_engines_behaviours(session):
    assert set(SCENARIOS) <= set(BEHAVIOURS)
    for name in SCENARIOS:
        for sid in session.site_ids:
            ours = make_behaviour(name, session=session, site_id=sid)
            theirs = make_behaviours(name, session)[sid]
            for t in (0.0, 0.7, 2.3, 5.1):
                assert ours.command(t) == theirs.command(t)
    with pytest.raises(BehaviourError, match="needs the session"):
        make_behaviour("push-together")


def test_sine_velocity_is_the_derivative_of_position():
    b = Sine((0.0, 0.0, 0.0), (0.02, 0.0, 0.0), 0.5)
    h = 1e-6
    for t in (0.1, 0.9, 1.7):
        dx = (b.command(t + h).intent_position_m[0] - b.command(t - h).intent_position_m[0]) / (2 * h)
        assert b.command(t).intent_velocity_m_per_s[0] == pytest.approx(dx, rel=1e-5, abs=1e-9)


def test_reach_is_minimum_jerk_between_targets():
    r = Reach((0.0, 0.0, 0.0), ((0.1, 0.0, 0.0),), move_s=1.0, dwell_s=0.5, repeat=True)
    assert r.command(0.0).intent_position_m == (0.0, 0.0, 0.0)
    mid = r.command(0.5)
    assert mid.intent_position_m[0] == pytest.approx(0.05)          # symmetric profile
    assert mid.intent_velocity_m_per_s[0] == pytest.approx(1.875 * 0.1)  # peak 15/8 * D/T
    assert r.command(1.2).intent_position_m[0] == pytest.approx(0.1)    # dwelling
    assert r.command(3.0).intent_position_m[0] == pytest.approx(0.0)    # back home, repeating
    assert r.command(3.5).intent_position_m[0] == pytest.approx(0.05)


def test_reach_and_sine_demos_move_toward_the_box_face(session):
    for sid in session.site_ids:
        rest = rest_position(session, sid)
        for name in ("sine", "reach"):
            b = make_behaviour(name, session=session, site_id=sid)
            pts = [b.command(t / 10).intent_position_m for t in range(40)]
            # Closest approach to the box centre is inside the face (|y| < half extent).
            closest = min(abs(p[1]) for p in pts)
            assert closest < session.box.half_extents_m[1] < abs(rest[1])


def test_replay_interpolates_and_loops(tmp_path):
    p = tmp_path / "trace.csv"
    p.write_text("t_s,x_m,y_m,z_m,fx_n,fy_n,fz_n\n1.0,0,0,0,0,0,0\n2.0,0.1,0,0,0,2,0\n3.0,0.1,0.1,0,0,0,0\n")
    b = load_replay(p, loop=True)
    c = b.command(0.5)
    assert c.intent_position_m == pytest.approx((0.05, 0.0, 0.0))
    assert c.intent_velocity_m_per_s == pytest.approx((0.1, 0.0, 0.0))
    assert c.exogenous_force_n == pytest.approx((0.0, 1.0, 0.0))
    assert b.command(2.5).intent_position_m == pytest.approx(c.intent_position_m)  # looped
    p.write_text("t_s,x_m\n0,1\n0.1,2\n")
    with pytest.raises(BehaviourError, match="columns"):
        load_replay(p)


def test_replay_of_an_engine_trace_follows_that_sites_hip(tmp_path, session):
    from cohaptic.engine.trace import trace_columns, write_csv
    import numpy as np

    cols = trace_columns(session.site_ids)
    table = np.zeros((3, len(cols)))
    table[:, 0] = [0.0, 0.001, 0.002]
    table[:, cols.index("hip2_y_m")] = [0.01, 0.02, 0.03]
    table[:, cols.index("force2_y_n")] = 5.0           # rendered to the user: not replayed
    p = write_csv(tmp_path / "trace.csv", cols, table)
    b = make_behaviour("replay", session=session, site_id=2, trace=p)
    c = b.command(0.0015)
    assert c.intent_position_m == pytest.approx((0.0, 0.025, 0.0))
    assert c.exogenous_force_n == (0.0, 0.0, 0.0)


def test_script_sequence(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text("""
[[step]]
kind = "hold"
duration_s = 1.0
[[step]]
kind = "reach"
duration_s = 1.0
by_m = [0.0, 0.04, 0.0]
[[step]]
kind = "push"
duration_s = 2.0
force_n = [0.0, 2.0, 0.0]
ramp_s = 0.5
""")
    s = load_script(p, (0.0, -0.05, 0.0))
    assert s.duration_s == 4.0
    assert s.command(0.5).intent_position_m == (0.0, -0.05, 0.0)
    assert s.command(1.5).intent_position_m[1] == pytest.approx(-0.03)
    assert s.command(2.25).exogenous_force_n[1] == pytest.approx(1.0)
    assert s.command(3.0).exogenous_force_n[1] == pytest.approx(2.0)
    assert s.command(3.0).intent_position_m[1] == pytest.approx(-0.01)
    p.write_text('[[step]]\nkind = "jump"\nduration_s = 1\n')
    with pytest.raises(BehaviourError, match="kind"):
        load_script(p, (0, 0, 0))


def test_a_hand_driven_by_reach_gets_there():
    b = Reach((0.0, 0.0, 0.0), ((0.05, 0.0, 0.0),), move_s=0.5, dwell_s=1.0, repeat=False)
    hand = SimulatedHand(position_m=(0.0, 0.0, 0.0))
    for k in range(1400):
        hand.step(b.command(k * 1e-3), (0.0, 0.0, 0.0))
    assert hand.position[0] == pytest.approx(0.05, abs=1e-3)
    assert not math.isnan(hand.velocity[0])


def test_unknown_behaviour():
    with pytest.raises(BehaviourError, match="unknown behaviour"):
        make_behaviour("moonwalk")
    with pytest.raises(BehaviourError, match="trace"):
        make_behaviour("replay")
