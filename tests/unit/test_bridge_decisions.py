"""The bridge's pure decisions: the horizon controller (minimum samples, slew, deadband,
stall hold) and the session-announcement flood (applied once, forwarded once, bad
announcements rejected by reason)."""

from __future__ import annotations

import json

import pytest

from cohaptic.bridge.announcements import AnnouncementFlood
from cohaptic.bridge.horizon import (HORIZON_SLEW_S_PER_S, MIN_RTT_SAMPLES, STALL_HOLD_S,
                                     HorizonController, StallHold)
from cohaptic.engine import load_session


def test_horizon_waits_for_enough_samples_then_slews_from_the_configured_delay():
    c = HorizonController()
    assert c.step(0.2, MIN_RTT_SAMPLES - 1, 0.080, 0.1) is None and not c.measured
    assert c.in_use_s(0.080) == 0.080
    h = c.step(0.2, MIN_RTT_SAMPLES, 0.080, 0.1)       # target 100 ms, one 0.1 s step
    assert h == pytest.approx(0.080 + HORIZON_SLEW_S_PER_S * 0.1)
    assert c.measured and c.in_use_s(0.080) == h


def test_horizon_ignores_insane_targets_and_changes_below_the_deadband():
    c = HorizonController()
    assert c.step(float("nan"), 100, 0.080, 0.1) is None
    assert c.step(-0.01, 100, 0.080, 0.1) is None
    assert c.step(0.160, 100, 0.080, 0.1) is not None   # first post: at the target already
    assert c.step(0.1601, 100, 0.080, 0.1) is None      # 50 µs: not worth a message


def test_stall_holds_horizons_for_the_hold_time():
    s = StallHold(0.1, now_s=0.0)
    assert s.wake(0.1) == (pytest.approx(0.1), 0.0) and not s.holding(0.1)
    dt, late = s.wake(0.6)                              # woke 0.4 s late
    assert late == pytest.approx(0.4) and s.stalls == 1
    assert s.holding(0.6 + STALL_HOLD_S - 0.01) and not s.holding(0.6 + STALL_HOLD_S)
    assert s.step_dt_s(dt) == pytest.approx(0.2)        # no jump after a stall


SESSION = load_session("three-user")


def _announcement(session, origin: int = 1) -> dict:
    return json.loads(AnnouncementFlood(origin, "boot").announce(session))


def test_a_change_is_forwarded_and_applied_once():
    new = SESSION.with_scheme("predictive")
    assert new.fingerprint() != SESSION.fingerprint()
    flood = AnnouncementFlood(2, "b2")
    msg = _announcement(new)
    first = flood.decide(msg, SESSION)
    assert first.reject is None and first.forward is not None
    assert first.apply is not None and first.apply.fingerprint() == new.fingerprint()
    again = flood.decide(msg, new)
    assert again.forward is None and again.apply is None and again.reject is None


def test_the_session_in_force_is_forwarded_but_not_applied():
    v = AnnouncementFlood(2, "b2").decide(_announcement(SESSION), SESSION)
    assert v.forward is not None and v.apply is None


def test_own_announcement_echoed_back_is_dropped():
    flood = AnnouncementFlood(2, "b2")
    msg = json.loads(flood.announce(SESSION))
    v = flood.decide(msg, SESSION)
    assert v.forward is None and v.apply is None


def test_bad_announcements_are_rejected_by_reason():
    flood = AnnouncementFlood(2, "b2")
    msg = _announcement(SESSION)
    assert flood.decide({"id": 3, "session": {}, "fingerprint": "x"}, SESSION).reject == "malformed"
    assert flood.decide(dict(msg, id="a", fingerprint="0" * 16),
                        SESSION).reject == "session_fingerprint"
    assert flood.decide(dict(msg, id="b", session={"nonsense": 1}),
                        SESSION).reject == "session_invalid"
    two = load_session("two-user-prediction")            # sites 1-2 only: another mesh
    assert flood.decide(_announcement(two), SESSION).reject == "session_structure"
