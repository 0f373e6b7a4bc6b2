"""The loop's deadlines: ticks are due at t0 + k·Tc (a late loop catches up back to back,
counting lateness, and only re-bases beyond RESYNC_S); the trace row is the engine's."""

from __future__ import annotations

import pytest

from cohaptic.engine import load_session
from cohaptic.engine.site import SiteVE
from cohaptic.engine.trace import TraceRecorder, trace_columns, trace_row
from cohaptic.site.timing import RESYNC_S, Deadlines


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
