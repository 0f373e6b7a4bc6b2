"""Drifting round trips in the simulator, and sites that follow a schedule: what the
sites measure is the true delay, the follower keeps a row through its hysteresis and
never extrapolates, a switch ramps the couplers, and a design the model calls unstable
past its range is held by the backstop where the fixed design fails."""

from __future__ import annotations

import math

import pytest
from cohaptic.analysis.schedule import build_schedule, candidate_of, grid_rtts_s
from cohaptic.analysis.schedule_follow import (
    BLEND_S,
    ScheduleFollower,
    auto_schedule,
    blend,
    run_drift,
    with_backstop,
)
from cohaptic.analysis.stability import DEFAULT_DELTA, is_stable
from cohaptic.cli import main
from cohaptic.engine import load_session
from cohaptic.engine.drift import DriftingRun, DriftProfile
from cohaptic.engine.errors import CohapticError
from cohaptic.engine.scenarios import make_behaviours
from cohaptic.engine.simulator import Simulator

PREDICTION = "two-user-prediction"


def test_a_profile_ramps_through_evenly_spread_round_trips():
    p = DriftProfile.parse("80,480,80", 90.0)
    assert p.rtt_s(0.0) == pytest.approx(0.080)
    assert p.rtt_s(22.5) == pytest.approx(0.280)
    assert p.rtt_s(45.0) == pytest.approx(0.480)
    assert p.rtt_s(200.0) == pytest.approx(0.080)
    assert p.peak_s == pytest.approx(0.480)


def test_two_points_at_one_time_are_a_step():
    p = DriftProfile.parse("0:80,30:80,30:480", 60.0)
    assert p.rtt_s(29.999) == pytest.approx(0.080)
    assert p.rtt_s(30.0) == pytest.approx(0.480)
    assert p.rtt_s(50.0) == pytest.approx(0.480)


@pytest.mark.parametrize("text", ["", "80,x", "0:80,30", "10:80,5:90", "80,-5", "0:80:3"])
def test_a_bad_profile_is_one_line(text):
    with pytest.raises(CohapticError, match="--drift"):
        DriftProfile.parse(text, 10.0)


def test_the_sites_measure_the_round_trip_they_are_given_and_their_horizon_follows():
    s = load_session(PREDICTION).with_rtt(0.080)
    sim = Simulator(s, make_behaviours("push-together", s))
    run = DriftingRun(sim, DriftProfile.parse("0:80,1:80,1:160", 4.0))
    run.run(4.0, record=False)
    at = {round(t, 3): (true, meas) for t, true, meas in run.rtt_trace}
    # before the step: the measured round trip is the true one to a packet's hold (8 ms)
    true, meas = at[0.896]
    assert true == pytest.approx(0.080) and 0.080 - 1e-9 <= meas <= 0.080 + 0.008
    true, meas = at[max(at)]
    assert true == pytest.approx(0.160) and 0.160 - 1e-9 <= meas <= 0.160 + 0.008
    # the horizon moved toward half the measured round trip at 5 ms per second
    for site in sim.sites.values():
        for h in site.horizon_s.values():
            assert 0.040 < h <= 0.080
            assert h == pytest.approx(0.040 + 0.005 * 3.0, abs=0.002)


@pytest.fixture(scope="module")
def presets_schedule():
    base = load_session(PREDICTION)
    names = (PREDICTION, "two-user-ff-prediction", "two-user-no-prediction")
    return build_schedule(base, [candidate_of(load_session(n)) for n in names],
                          grid_rtts_s(base, 0, 480, 32))


def test_the_follower_holds_a_row_through_its_hysteresis_and_does_not_flap(presets_schedule):
    base = load_session(PREDICTION)
    f = ScheduleFollower(presets_schedule, base)
    row0 = presets_schedule.rows[0]
    f.active = f.choose(row0.rtt_lo_s + 0.01)
    assert f.active.row == 0
    hold_hi = row0.hold_range_s[1]
    assert hold_hi > row0.rtt_hi_s
    changes = 0
    for k in range(200):   # jitter around the band edge, inside the hold range
        rtt = row0.rtt_hi_s + (hold_hi - row0.rtt_hi_s) * (0.5 + 0.5 * math.sin(k))
        c = f.choose(rtt)
        changes += c != f.active
        f.active = c
    assert changes == 0
    up = f.choose(hold_hi + 0.001)
    assert up.row == 1


def test_past_the_range_is_the_backstop_on_the_current_design_never_a_row(presets_schedule):
    base = load_session(PREDICTION)
    f = ScheduleFollower(presets_schedule, base)
    f.active = f.choose(0.1)
    past = f.choose(presets_schedule.range_s[1] + 0.05)
    assert past.backstop and past.row == f.active.row and "past the schedule" in past.reason
    s = f.session_for(past, base)
    assert s.passivity.enabled and s.force_predictor == "coupled"
    assert s.scheme == presets_schedule.rows[f.active.row].design.scheme
    f.active = past
    back = f.choose(0.1)           # back in range: released
    assert back.row == 0 and not back.backstop
    assert not f.session_for(back, base).passivity.enabled


def test_a_schedule_for_another_session_is_refused_by_the_follower(presets_schedule):
    with pytest.raises(CohapticError, match="does not fit"):
        ScheduleFollower(presets_schedule, load_session("three-user"))


def test_a_blend_interpolates_every_gain_and_ends_exactly_on_the_new_design():
    a, b = load_session(PREDICTION), load_session("two-user-no-prediction")
    mid = blend(a, b, 0.5)
    ga, gb, gm = (s.gains(1, 2) for s in (a, b, mid))
    assert gm.copy_stiffness_n_per_m == pytest.approx(
        (ga.copy_stiffness_n_per_m + gb.copy_stiffness_n_per_m) / 2)
    assert mid.site(1).local_stiffness_n_per_m == pytest.approx(
        (a.site(1).local_stiffness_n_per_m + b.site(1).local_stiffness_n_per_m) / 2)
    assert blend(a, b, 1.0).fingerprint() == b.fingerprint()
    assert blend(a, b, 0.0).fingerprint() == a.fingerprint()
    ff = load_session("two-user-ff-prediction")
    half = blend(ff, b, 0.5)      # the feedforward fades out instead of stepping
    assert half.scheme == "ff-predictive"
    assert half.feedforward_gain == pytest.approx(ff.feedforward_gain / 2)
    engaged = with_backstop(a, True)
    assert blend(engaged, a, 0.5).passivity.enabled   # released only at the blend's end


@pytest.fixture(scope="module")
def drifting_runs():
    s = load_session(PREDICTION)
    prof = DriftProfile.parse("80,480,80", 30.0)
    return {mode: run_drift(s, "push-together", prof, mode=mode, duration_s=30.0)
            for mode in ("fixed", "schedule")}


def test_the_fixed_prediction_design_fails_where_the_model_says_it_is_unstable(drifting_runs):
    s = load_session(PREDICTION)
    assert not is_stable(s.with_rtt(0.480), DEFAULT_DELTA)[0]
    fixed = drifting_runs["fixed"].summary
    assert not fixed["stable"] and fixed["guard_trips"] > 0


def test_safe_by_default_engages_the_backstop_exactly_past_the_models_range(drifting_runs):
    s = load_session(PREDICTION)
    auto = drifting_runs["schedule"]
    assert auto.summary["stable"] and auto.summary["guard_trips"] == 0
    sch = auto_schedule(s, 0.480)
    edge = sch.rows[0].rtt_hi_s
    assert is_stable(s.with_rtt(edge), DEFAULT_DELTA)[0]
    assert not is_stable(s.with_rtt(edge + 0.016), DEFAULT_DELTA)[0]
    engage, release = auto.switch_log
    assert engage["backstop"] and not release["backstop"]
    assert engage["t_s"] < release["t_s"]
    assert auto.summary["rms_discrepancy_m"] < drifting_runs["fixed"].summary["rms_discrepancy_m"] / 5


def _largest_force_step_n(result, t_from: float, t_to: float) -> float:
    import numpy as np
    tr = result.trace
    t = tr.column("t_s")
    window = (t >= t_from) & (t <= t_to)
    steps = [np.linalg.norm(np.diff(tr.positions("force", i)[window], axis=0), axis=1).max()
             for i in (1, 2)]
    return float(max(steps))


def test_a_switch_ramps_the_couplers_over_the_blend_instead_of_stepping(presets_schedule):
    s = load_session(PREDICTION)
    prof = DriftProfile.parse("0:80,1.5:80,1.5:260", 3.0)
    runs = {b: run_drift(s, "push-together", prof, mode="schedule", schedule=presets_schedule,
                         duration_s=3.0, blend_s=b) for b in (BLEND_S, 0.001)}
    switch_t = [r.switch_log[0]["t_s"] for r in runs.values()]
    assert switch_t[0] == pytest.approx(switch_t[1])
    assert all(r.summary["stable"] for r in runs.values())
    t0 = switch_t[0]
    blended = _largest_force_step_n(runs[BLEND_S], t0 - 0.002, t0 + BLEND_S + 0.002)
    stepped = _largest_force_step_n(runs[0.001], t0 - 0.002, t0 + BLEND_S + 0.002)
    assert blended < stepped / 3


def test_simulate_drift_reports_the_run_and_its_switches(capsys):
    assert main(["simulate", "--session", PREDICTION, "--scenario", "push-together",
                 "--drift", "0:80,1:80,1:260", "--duration-s", "2", "--follow", "auto",
                 "--engine", "reference", "--json"]) == 0
    import json
    out = json.loads(capsys.readouterr().out)
    assert out["mode"] == "schedule" and out["switches"] == 1
    assert out["switch_log"][0]["backstop"]


@pytest.mark.parametrize("argv, message", [
    (["--follow", "auto"], "--follow needs --drift"),
    (["--drift", "80,x"], "--drift"),
    (["--drift", "80,160", "--follow", "missing.toml"], "no schedule file"),
    (["--drift", "80,160", "--repeat", "3"], "one seed at a time"),
])
def test_bad_drift_input_is_one_line_and_exit_2(capsys, argv, message):
    code = main(["simulate", "--session", PREDICTION, "--scenario", "push-together",
                 "--duration-s", "1", *argv])
    err = capsys.readouterr().err.strip()
    assert code == 2 and message in err and len(err.splitlines()) == 1
