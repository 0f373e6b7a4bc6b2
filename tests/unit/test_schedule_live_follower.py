"""A site following a schedule live, against fakes of its session and its links: one
site proposes, the measured round trip picks the row with hysteresis, a refused change
is retried later, and the status says which row is in force and why."""

from __future__ import annotations

import pytest
from cohaptic.analysis.schedule import build_schedule, candidate_of, grid_rtts_s
from cohaptic.engine import load_session
from cohaptic.engine.errors import CohapticError
from cohaptic.site.schedule_live import LiveFollower

PRESETS = ("two-user-prediction", "two-user-ff-prediction", "two-user-no-prediction")


@pytest.fixture(scope="module")
def schedule():
    base = load_session(PRESETS[0])
    return build_schedule(base, [candidate_of(load_session(n)) for n in PRESETS],
                          grid_rtts_s(base, 0, 480, 32))


class _Mesh:
    """The session every site runs, changed only by an accepted proposal."""

    def __init__(self, refuse: int = 0) -> None:
        self.session = load_session(PRESETS[0])
        self.rtts = [0.080]
        self.proposals = []
        self.refuse = refuse

    def propose(self, new):
        self.proposals.append(new)
        if self.refuse:
            self.refuse -= 1
            raise CohapticError("the link to site(s) 2 is down")
        self.session = new


def _follower(schedule, mesh, site_id=1):
    return LiveFollower(schedule, site_id, lambda: mesh.session, lambda: list(mesh.rtts),
                        mesh.propose, retry_s=2.0, settle_looks=1)


def test_the_measured_round_trip_picks_the_row_and_the_status_says_why(schedule):
    mesh = _Mesh()
    f = _follower(schedule, mesh)
    assert f.status()["row"] == 1 and f.status()["why"] == "no round trip measured yet"
    assert f.step(0.0) is None                      # 80 ms: row 1, already in force
    mesh.rtts = [0.080, 0.200]                      # the worst link decides
    new = f.step(1.0)
    assert new is not None and new.scheme == schedule.rows[1].design.scheme
    st = f.status()
    assert st["row"] == 2 and st["wanted_row"] == 2 and "200 ms in row 2" in st["why"]
    assert st["measured_rtt_ms"] == pytest.approx(200.0) and st["switches"] == 1


def test_inside_the_hold_range_nothing_is_proposed(schedule):
    mesh = _Mesh()
    f = _follower(schedule, mesh)
    hi = schedule.rows[0].hold_range_s[1]
    for k in range(20):
        mesh.rtts = [schedule.rows[0].rtt_hi_s + (hi - schedule.rows[0].rtt_hi_s) * (k % 2)]
        f.step(float(k))
    assert mesh.proposals == []


def test_only_the_lowest_numbered_site_proposes(schedule):
    mesh = _Mesh()
    f = _follower(schedule, mesh, site_id=2)
    mesh.rtts = [0.200]
    assert f.step(0.0) is None and mesh.proposals == []
    assert f.status()["wanted_row"] == 2 and f.status()["row"] == 1 and not f.status()["proposer"]


def test_a_refused_change_is_retried_after_the_back_off(schedule):
    mesh = _Mesh(refuse=1)
    f = _follower(schedule, mesh)
    mesh.rtts = [0.200]
    assert f.step(0.0) is None and len(mesh.proposals) == 1
    assert f.status()["last_error"] == "the link to site(s) 2 is down"
    assert f.step(1.0) is None and len(mesh.proposals) == 1       # backing off
    assert f.step(2.5) is not None and len(mesh.proposals) == 2
    assert f.status()["refusals"] == 1 and f.status()["last_error"] is None


def test_past_the_range_the_backstop_is_wanted_and_no_row_is_extrapolated(schedule):
    mesh = _Mesh()
    f = _follower(schedule, mesh)
    mesh.rtts = [schedule.range_s[1] + 0.1]
    assert f.step(0.0) is None and mesh.proposals == []
    st = f.status()
    assert st["backstop_wanted"] and st["wanted_row"] == 1 and "past the schedule" in st["why"]


def test_a_schedule_for_another_session_is_refused(schedule):
    mesh = _Mesh()
    mesh.session = load_session("three-user")
    with pytest.raises(CohapticError, match="does not fit"):
        _follower(schedule, mesh)


def test_a_spike_of_the_measured_round_trip_is_not_a_new_row(schedule):
    mesh = _Mesh()
    f = LiveFollower(schedule, 1, lambda: mesh.session, lambda: list(mesh.rtts), mesh.propose,
                     settle_looks=3)
    for k, rtt in enumerate((0.08, 0.27, 0.08, 0.27, 0.27)):   # a stall's late echoes, then real
        mesh.rtts = [rtt]
        f.step(float(k))
    assert mesh.proposals == []
    mesh.rtts = [0.27]
    assert f.step(5.0) is not None and len(mesh.proposals) == 1
