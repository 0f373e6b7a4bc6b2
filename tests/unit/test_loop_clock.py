"""The loop's deadlines: ticks are due at t0 + k·Tc (a late loop catches up back to back,
counting lateness, and only re-bases beyond RESYNC_S), at the site's phase of the period
when given one; the loop's priority set-up; the trace row is the engine's."""

from __future__ import annotations

import math

import pytest

from cohaptic.engine import load_session
from cohaptic.engine.environment import SiteVE
from cohaptic.engine.trace import TraceRecorder, trace_columns, trace_row
from cohaptic.site.loop.clock import PHASE_SLOTS, RESYNC_S, Deadlines, loop_phase_s


class Clock:
    """A clock that moves 10 µs per read, and jumps when told."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        self.t += 1e-5
        return self.t


def test_held_up_loop_catches_up_on_the_same_deadlines():
    clock = Clock()
    d = Deadlines(0.001, 0.0, clock)
    t0 = d.t0
    d.wait()
    clock.t += 0.0105                                   # held up for 10.5 ms
    lates = [d.wait()[1] for _ in range(12)]
    assert lates[0] == pytest.approx(0.0095, abs=2e-4)  # deadline 1 was 9.5 ms ago
    assert all(a > b for a, b in zip(lates[:9], lates[1:10]))   # back to back, catching up
    assert lates[-1] < 1e-4 and d.resyncs == 0 and d.t0 == t0


def test_suspended_loop_rebases_its_deadlines():
    clock = Clock()
    d = Deadlines(0.001, 0.0, clock)
    d.wait()
    clock.t += 2 * RESYNC_S
    woke, late = d.wait()
    assert late > RESYNC_S and d.resyncs == 1
    assert d.wait()[1] < 2e-3                           # then on time again


def test_trace_row_matches_the_columns_and_the_recorder():
    session = load_session("two-user-prediction")
    site = SiteVE(session, 1, hip_pos=(0.0, 0.1, 0.0))
    site.step()
    row = trace_row(site.time_s, (site,))
    cols = trace_columns([1])
    assert len(row) == len(cols)
    assert row[cols.index("hip1_y_m")] == pytest.approx(site.hip_pos[1])
    rec = TraceRecorder([1], 1)
    rec.record(site.time_s, [site])
    assert list(rec.table[0]) == pytest.approx(row)


def _phase_of(t: float, dt: float) -> float:
    """``t mod dt`` folded to [-dt/2, dt/2) around 0, for comparing phases."""
    return (t + dt / 2) % dt - dt / 2


@pytest.mark.parametrize("slot", [1, 2, 3, 4])
def test_deadlines_sit_at_the_slots_phase_and_keep_it_through_a_resync(slot):
    dt = 0.001
    phase = loop_phase_s(slot, dt)
    assert phase == pytest.approx((slot - 1) * dt / PHASE_SLOTS)
    clock = Clock()
    clock.t += 0.000_37                                 # anywhere in a period
    start = clock.t
    d = Deadlines(dt, 0.0, clock, phase_s=phase)
    assert dt < d.t0 - start <= 2 * dt + 1e-9          # one period on, then to the phase
    due = []
    for k in range(6):
        if k == 3:
            clock.t += 2 * RESYNC_S + 0.000_61          # suspended, off the phase
        woke, late = d.wait()
        due.append(woke - late)
    assert d.resyncs == 1
    for t in due:
        assert _phase_of(t - phase, dt) == pytest.approx(0.0, abs=1e-9)
    assert [b - a for a, b in zip(due[:2], due[1:3])] == pytest.approx([dt, dt])


def test_the_sites_slots_are_a_quarter_period_apart():
    dt = 0.001
    phases = [loop_phase_s(k, dt) for k in (1, 2, 3, 4)]
    assert phases == pytest.approx([0.0, 0.25e-3, 0.5e-3, 0.75e-3])
    assert loop_phase_s(5, dt) == loop_phase_s(1, dt)   # more sites than slots: they share


@pytest.mark.parametrize("phase", [-1e-9, 0.001, 0.002, math.nan, math.inf, -math.inf])
def test_a_phase_outside_the_period_is_refused(phase):
    with pytest.raises(ValueError, match="phase"):
        Deadlines(0.001, 0.0, Clock(), phase_s=phase)


@pytest.mark.parametrize("dt", [0.0, -0.001, math.nan, math.inf])
def test_a_period_that_is_not_positive_and_finite_is_refused(dt):
    with pytest.raises(ValueError, match="period"):
        Deadlines(dt, 0.0, Clock())
