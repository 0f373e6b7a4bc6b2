"""Spectral radius (Ch 6 B): the rigid z = 1 mode, configurations, refusals."""

from __future__ import annotations

import numpy as np
import pytest

from cohaptic.analysis import build_model, is_stable, spectral_radius
from cohaptic.engine import SessionError, load_session, parse_session


def test_free_motion_has_exactly_one_rigid_mode_and_it_is_left_out():
    s = load_session("two-user-ff-prediction")
    m = build_model(s, environment="free")
    lam = np.linalg.eigvals(m.A)
    near_one = np.abs(lam - 1.0) < 1e-9
    assert near_one.sum() == 1
    assert spectral_radius(m) == pytest.approx(np.max(np.abs(lam[~near_one])), abs=0.0)
    assert spectral_radius(m) < 1.0


def test_contact_keeps_every_eigenvalue():
    m = build_model(load_session("two-user-ff-prediction"), environment="contact")
    lam = np.linalg.eigvals(m.A)
    assert np.min(np.abs(lam - 1.0)) > 1e-3
    assert spectral_radius(m) == pytest.approx(np.max(np.abs(lam)), abs=0.0)


def test_uncoupled_users_have_no_hand_in_the_model():
    s = load_session("three-user")
    m = build_model(s, coupled=[3])
    assert {site for name, site in m.outputs if name == "x_h"} == {3}
    none = build_model(s, coupled=[])
    assert not any(name == "x_h" for name, _ in none.outputs)
    # two states (x_o, v_o) per site, two sent signals (x_o, v_o) per packet slot
    lines = sum(n for _, _, n in none.links)
    assert none.A.shape[0] == 3 * 2 + 2 * lines


def test_prediction_gains_without_prediction_are_refused():
    """Thesis 7.2.1: the Prediction design needs its predictor (here: the copies alone,
    no user coupled, lose their margin: ρ ≈ 0.9986 > δ)."""
    s = load_session("two-user-prediction")
    assert is_stable(s)[0]
    ok, worst = is_stable(s.with_scheme("distributed"))
    assert not ok and 0.99 < worst < 1.0


def test_very_long_delay_without_prediction_is_unstable():
    ok, worst = is_stable(load_session("two-user-no-prediction").with_rtt(2 * 40 * 0.008))
    assert not ok and worst > 1.0


def test_all_users_configuration_is_optional():
    s = load_session("two-user-no-prediction")
    assert is_stable(s)[0]
    ok, worst = is_stable(s, include_all_users=True)
    assert not ok and worst > 1.0


def test_a_delay_off_its_links_packet_period_is_refused():
    doc = load_session("three-user").to_dict()
    doc["links"][1]["packet_period_s"] = 0.016      # 1-3 is 40 ms one way: 2.5 packets
    with pytest.raises(SessionError, match="whole number of packet periods"):
        build_model(parse_session(doc))
