"""The agreement's bookkeeping and the stability rule, as pure functions (no sockets)."""

from __future__ import annotations

import dataclasses
import json

import pytest

from cohaptic.bridge.agreement import (ChangeAgreement, apply_tick, live_change,
                                       live_change_problem, tick_time_unix_s)
from cohaptic.engine import load_session
from cohaptic.site.session_control import GROWTH_LIMIT, PAST_ONE_SLACK, stability_problem

S = load_session("three-user")


def _gain(session, k):
    return session.replace(sites=tuple(dataclasses.replace(s, local_stiffness_n_per_m=k)
                                       if s.site_id == 1 else s for s in session.sites))


def _three():
    return {i: ChangeAgreement(i, (1, 2, 3), "b") for i in (1, 2, 3)}


def test_every_vote_yes_then_one_commit_at_one_tick():
    ag = _three()
    new = _gain(S, 2100.0)
    p, text = ag[1].propose(S, new, 0.0)
    for i in (2, 3):
        got = ag[i].receive(json.loads(text), S, 0.1)
        assert got.vote_on is not None and got.forward is not None
        vote = json.loads(ag[i].vote(got.vote_on, None))
        decided = ag[1].receive(vote, S, 0.2)
    assert decided.decided is p and ag[1].all_voted(p)
    commit = json.loads(ag[1].commit(p, 1234))
    for i in (2, 3):
        got = ag[i].receive(commit, S, 0.3)
        assert got.commit is not None and got.commit.tick == 1234
        assert got.commit.session.fingerprint() == new.fingerprint()
    assert ag[2].receive(commit, S, 0.4).commit is None        # an echo: once only


def test_a_refusal_a_lost_link_or_a_deadline_aborts():
    ag = _three()
    p, text = ag[1].propose(S, _gain(S, 2100.0), 0.0, timeout_s=5.0)
    got = ag[2].receive(json.loads(text), S, 0.0)
    refusal = json.loads(ag[2].vote(got.vote_on, "unstable", unavailable=False))
    assert got.vote_on.outcome.startswith("site 2 refused")
    d = ag[1].receive(refusal, S, 0.1)
    assert d.decided is p and "site 2 refused: unstable" in p.outcome and not p.unavailable
    # a later commit cannot revive an aborted proposal at a voter
    assert ag[2].receive({"type": "commit", "id": p.pid, "tick": 5}, S, 0.2).commit is None
    q, text = ag[1].propose(S, _gain(S, 2200.0), 1.0, timeout_s=5.0)
    assert [x.pid for x in ag[1].link_lost(3)] == [q.pid] and "site 3" in q.outcome
    r, _ = ag[1].propose(S, _gain(S, 2300.0), 2.0, timeout_s=5.0)
    assert ag[1].expire(6.0) == [] and ag[1].expire(7.1) == [r]


def test_malformed_and_forged_frames_are_rejected():
    ag = ChangeAgreement(2, (1, 2, 3), "b")
    base = {"type": "propose", "id": "1:x:1", "origin": 1, "base": S.fingerprint(),
            "fingerprint": S.fingerprint(), "session": S.to_dict(), "timeout_s": 5.0}
    assert ag.receive({**base, "origin": 9}, S, 0).reject == "agreement_malformed"
    assert ag.receive({**base, "id": "1:x:2", "timeout_s": 1e9}, S, 0).reject == "agreement_malformed"
    assert ag.receive({**base, "id": "1:x:3", "fingerprint": "0" * 16}, S, 0).reject == "session_fingerprint"
    assert ag.receive({**base, "id": 7}, S, 0).reject == "agreement_malformed"
    assert ag.receive({"type": "vote", "id": "nope", "site": 1, "ok": True}, S, 0).forward


def test_only_the_scheme_and_gains_may_change_live():
    assert live_change_problem(S, _gain(S, 2100.0)) is None
    assert live_change_problem(S, S.with_scheme("predictive")) is None
    heavier = S.replace(box=dataclasses.replace(S.box, mass_kg=S.box.mass_kg * 2))
    assert "only the scheme and gains" in live_change_problem(S, heavier)
    limit = S.replace(sites=tuple(dataclasses.replace(s, max_force_n=99.0) for s in S.sites))
    assert live_change_problem(S, limit) is not None
    assert "centralized" in live_change_problem(S, S.with_scheme("centralized"))
    delays = S.with_rtt(0.5)                      # a peer's delays are its own, not agreed
    assert live_change(delays, _gain(S, 2100.0)).links[0].forward == delays.links[0].forward


def test_the_shared_tick_is_ahead_and_the_same_for_every_site():
    t = apply_tick(1000.0, 0.001)
    assert t == apply_tick(1000.0, 0.001) and tick_time_unix_s(t, 0.001) >= 1000.0 + 0.3 - 1e-9


RADII = {"free:user1": 0.95, "free:user2": 0.95, "free:user3": 0.95, "free:all_users": 0.95,
         "free:no_user": 0.95}


def test_the_thesis_check_keeps_delta_and_the_others_may_not_grow():
    assert stability_problem(RADII, lambda: None, 0.99, 3) is None
    # the forcing user (highest id) and no user: under delta, reported first
    got = stability_problem({**RADII, "free:user3": 0.995, "free:user1": 5.0}, lambda: None, 0.99, 3)
    assert got == ("user 3 coupled alone, free motion", 0.995, 0.99)
    # another user alone past 1 (the check that let site 1's gain through)
    got = stability_problem({**RADII, "free:user1": 4285.0}, lambda: None, 0.99, 3)
    assert got[:2] == ("user 1 coupled alone, free motion", 4285.0)
    # between delta and the growth limit: kept (three-user's own user 1 sits at 0.992,
    # two-user-no-prediction with every user coupled at 1.0023)
    assert stability_problem({**RADII, "free:user1": 0.992}, lambda: None, 0.99, 3) is None
    assert stability_problem({**RADII, "free:all_users": 1.0023}, lambda: None, 0.99, 3) is None
    # already past the limit in force: no more than the slack worse
    old = {**RADII, "free:all_users": 1.05}
    assert stability_problem({**RADII, "free:all_users": 1.05}, lambda: old, 0.99, 3) is None
    worse = 1.05 + 2 * PAST_ONE_SLACK
    assert stability_problem({**RADII, "free:all_users": worse}, lambda: old, 0.99, 3) is not None
    assert GROWTH_LIMIT == 1.01


@pytest.mark.parametrize("k", [2100.0])
def test_a_proposal_carries_a_parseable_session(k):
    _, text = ChangeAgreement(1, (1, 2), "b").propose(S, _gain(S, k), 0.0)
    msg = json.loads(text)
    assert msg["type"] == "propose" and msg["fingerprint"] == _gain(S, k).fingerprint()
