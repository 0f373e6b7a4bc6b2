"""Gain schedules: every band's design is stable by the linear model where it is used,
the choice is the model's best, the table round-trips, and bad schedules are refused."""

from __future__ import annotations

import dataclasses

import pytest
from cohaptic.analysis.evaluate import evaluate
from cohaptic.analysis.optimize import objective_of
from cohaptic.analysis.schedule import (
    Schedule,
    ScheduleError,
    ScheduleRow,
    build_schedule,
    candidate_of,
    grid_rtts_s,
    session_key,
)
from cohaptic.analysis.schedule_table import (
    load_schedule,
    parse_schedule,
    schedule_to_toml,
)
from cohaptic.analysis.stability import DEFAULT_DELTA, is_stable
from cohaptic.cli import main
from cohaptic.engine import load_session

PRESETS = ("two-user-prediction", "two-user-ff-prediction", "two-user-no-prediction")


@pytest.fixture(scope="module")
def base():
    return load_session(PRESETS[0])


@pytest.fixture(scope="module")
def candidates():
    return [candidate_of(load_session(n)) for n in PRESETS]


@pytest.fixture(scope="module")
def schedule(base, candidates):
    return build_schedule(base, candidates, grid_rtts_s(base, 0, 480, 32))


def _stable_at(base, row: ScheduleRow, rtt_s: float) -> bool:
    return is_stable(row.design.session(base).with_rtt(rtt_s), DEFAULT_DELTA)[0]


def test_every_band_design_is_stable_by_the_model_at_its_band_and_hold_edges(base, schedule):
    first_grid = grid_rtts_s(base, 0, 480, 32)[0]
    designed = [r for r in schedule.rows if not r.backstop]
    assert len(designed) >= 2
    for row in designed:
        lo, hi = row.hold_range_s
        for edge in {max(row.rtt_lo_s, first_grid), row.rtt_hi_s, max(lo, first_grid), hi}:
            assert _stable_at(base, row, edge), f"{row.describe()} at {edge * 1e3:g} ms"
        assert row.radius_lo < DEFAULT_DELTA and row.radius_hi < DEFAULT_DELTA


def test_no_candidate_is_stable_inside_a_backstop_band(base, schedule, candidates):
    backstops = [r for r in schedule.rows if r.backstop]
    assert backstops, "at 480 ms none of the published designs is stable with ρ < 0.99"
    row = backstops[-1]
    inside = [r for r in grid_rtts_s(base, 0, 480, 32) if row.rtt_lo_s < r <= row.rtt_hi_s]
    for rtt in inside:
        for c in candidates:
            assert not is_stable(c.session(base).with_rtt(rtt), DEFAULT_DELTA)[0]


def test_each_grid_point_runs_the_stable_design_with_the_lowest_eq_6_1(base, schedule, candidates):
    for rtt in (0.064, 0.192, 0.256):
        row = schedule.rows[schedule.row_index(rtt)]
        scores = {}
        for c in candidates:
            s = c.session(base).with_rtt(rtt)
            if is_stable(s, DEFAULT_DELTA)[0]:
                scores[c.label] = objective_of(evaluate(s))
        best = min(scores, key=scores.get)
        # at a band edge the lower design may be kept (it is stable there too)
        assert row.design.label == best or row.rtt_hi_s == pytest.approx(rtt)


def test_bands_are_contiguous_and_a_delay_past_the_range_has_no_row(schedule):
    rows = schedule.rows
    assert rows[0].rtt_lo_s == 0.0
    for a, b in zip(rows, rows[1:]):
        assert a.rtt_hi_s == pytest.approx(b.rtt_lo_s)
    assert schedule.row_index(rows[-1].rtt_hi_s) == len(rows) - 1
    assert schedule.row_index(rows[-1].rtt_hi_s + 0.001) is None


def test_the_table_round_trips(tmp_path, schedule):
    path = tmp_path / "schedule.toml"
    path.write_text(schedule_to_toml(schedule))
    back = load_schedule(path)
    assert back.key == schedule.key and back.session_name == schedule.session_name
    assert len(back.rows) == len(schedule.rows)
    for a, b in zip(back.rows, schedule.rows):
        assert (a.rtt_lo_s, a.rtt_hi_s, a.hold_range_s, a.backstop) == \
            (b.rtt_lo_s, b.rtt_hi_s, b.hold_range_s, b.backstop)
        assert a.design.same_design(b.design)


def test_a_row_applied_gives_that_design_exactly(base, schedule):
    row = schedule.rows[0]
    applied = row.design.session(base)
    preset = load_session(row.design.label)
    assert applied.fingerprint() == preset.fingerprint()


def test_a_schedule_for_another_session_is_refused_with_the_reason(schedule):
    other = load_session("three-user")
    assert session_key(other) != schedule.key
    with pytest.raises(ScheduleError, match="does not fit session 'three-user'"):
        schedule.check_session(other)
    heavier = load_session(PRESETS[1])
    heavier = heavier.replace(box=dataclasses.replace(heavier.box, mass_kg=0.8))
    with pytest.raises(ScheduleError, match="masses"):
        schedule.check_session(heavier)
    schedule.check_session(load_session(PRESETS[2]))   # another design of the same session


def _doc(schedule: Schedule) -> dict:
    import tomllib
    return tomllib.loads(schedule_to_toml(schedule))


def test_overlapping_bands_are_an_error_naming_the_rows(schedule):
    doc = _doc(schedule)
    doc["schedule"][1]["rtt_lo_s"] = doc["schedule"][0]["rtt_hi_s"] - 0.016
    doc["schedule"][1]["hold_lo_s"] = doc["schedule"][1]["rtt_lo_s"]
    with pytest.raises(ScheduleError, match="rows 1 and 2 overlap"):
        parse_schedule(doc)


def test_a_gap_between_bands_is_an_error_naming_the_rows(schedule):
    doc = _doc(schedule)
    doc["schedule"][2]["rtt_lo_s"] = doc["schedule"][1]["rtt_hi_s"] + 0.016
    doc["schedule"][2]["hold_lo_s"] = doc["schedule"][2]["rtt_lo_s"]
    with pytest.raises(ScheduleError, match="rows 2 and 3 leave a gap"):
        parse_schedule(doc)


@pytest.mark.parametrize("field, value, message", [
    ("scheme", "teleport", "unknown scheme"),
    ("rtt_hi_s", float("nan"), "finite"),
    ("pairs", [[1, 2, 1.0]], "must be 6 numbers"),
    ("local", [[1, -5.0, 1.0]], ">= 0"),
    ("colour", "red", "unknown field 'colour'"),
])
def test_a_bad_row_is_one_line_naming_the_row(schedule, field, value, message):
    doc = _doc(schedule)
    doc["schedule"][0][field] = value
    with pytest.raises(ScheduleError, match=message) as err:
        parse_schedule(doc)
    assert str(err.value).startswith("row 1") or "unknown field" in str(err.value)


def test_the_command_writes_the_table_and_the_plot(tmp_path, capsys):
    out = tmp_path / "s.toml"
    assert main(["schedule", "--session", PRESETS[0], "--rtt-ms", "64:256:64",
                 "--designs", ",".join(PRESETS), "--out", str(out), "--json"]) == 0
    import json
    summary = json.loads(capsys.readouterr().out)
    assert summary["grid_points"] == 4
    sched = load_schedule(out)
    sched.check_session(load_session(PRESETS[0]))
    assert (tmp_path / "s.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("argv, message", [
    (["--designs", "three-user"], "is not a design of session"),
    (["--designs", "two-user-prediction", "--rtt-ms", "0:10:5"], "needs two round trips"),
    (["--designs", "two-user-prediction", "--rtt-ms", "a:b"], "expected START:STOP:STEP"),
    (["--designs", "two-user-prediction", "--delta", "1.5"], "--delta"),
    (["--designs", "nope.toml"], "no preset or file"),
])
def test_bad_command_input_is_one_line_and_exit_2(tmp_path, capsys, argv, message):
    code = main(["schedule", "--session", PRESETS[0], "--out", str(tmp_path / "x.toml"), *argv])
    err = capsys.readouterr().err.strip()
    assert code == 2 and message in err and len(err.splitlines()) == 1


def test_the_squeeze_aware_objective_keeps_prediction_where_eq_6_1_prefers_feedforward(base, candidates):
    grid = grid_rtts_s(base, 128, 192, 32)
    thesis = build_schedule(base, candidates, grid)
    squeeze = build_schedule(base, candidates, grid, objective="squeeze-aware")
    at = 0.144       # inside the first band (a boundary goes where both designs hold)
    assert thesis.rows[thesis.row_index(at)].design.label == "two-user-ff-prediction"
    assert squeeze.rows[squeeze.row_index(at)].design.label == "two-user-prediction"
