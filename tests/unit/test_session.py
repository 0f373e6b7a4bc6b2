"""Sessions: presets load, round-trip through TOML, and bad input names its field."""

from __future__ import annotations

import math

import pytest

from cohaptic.engine import PRESETS, SessionError, load_session, parse_session, session_to_toml
from cohaptic.engine.session import _session_to_doc


def _doc(**top):
    base = _session_to_doc(load_session("two-user-prediction"))
    base.update(top)
    return base


@pytest.mark.parametrize("name", PRESETS)
def test_presets_load_and_round_trip(name, tmp_path):
    s = load_session(name)
    path = tmp_path / "s.toml"
    path.write_text(session_to_toml(s))
    again = load_session(path)
    assert again.fingerprint() == s.fingerprint()
    assert again == s.replace(name=again.name)


def test_three_user_delays_match_the_thesis():
    s = load_session("three-user")
    rtt = {frozenset((ln.a, ln.b)): ln.rtt_s for ln in s.links}
    assert rtt[frozenset((1, 2))] == pytest.approx(0.176)
    assert rtt[frozenset((1, 3))] == pytest.approx(0.080)
    assert rtt[frozenset((2, 3))] == pytest.approx(0.112)
    assert s.gains(3, 1).copy_stiffness_n_per_m == 48.6
    assert s.gains(1, 3).copy_stiffness_n_per_m == 48.6


def _bad_link(**fields):
    doc = _doc()
    doc["links"][0].update(fields)
    return doc


@pytest.mark.parametrize(
    "doc, field",
    [
        (lambda: _doc(scheme="telepathy"), "scheme"),
        (lambda: _doc(box={"mass_kg": -0.4}), "box.mass_kg"),
        (lambda: _bad_link(copy_stiffness_n_per_m=-1.0), "links[0].copy_stiffness_n_per_m"),
        (lambda: _bad_link(user_damping_n_s_per_m=math.nan), "links[0].user_damping_n_s_per_m"),
        (lambda: _bad_link(sites=[1, 7]), "links[0].sites"),
        (lambda: _bad_link(one_way_delay_s=0.0885), "links[0].one_way_delay_s"),
        (lambda: _bad_link(packet_period_s=0.0085), "links[0].packet_period_s"),
        (lambda: _doc(links=[]), "links"),
        (lambda: _doc(topology="mesh"), "topology"),
        (lambda: _doc(colour="red"), "colour"),
    ],
)
def test_invalid_sessions_name_the_field(doc, field):
    with pytest.raises(SessionError) as info:
        parse_session(doc())
    assert info.value.field == field
    assert field in str(info.value)


def test_fingerprint_ignores_delay_but_not_gains():
    s = load_session("two-user-ff-prediction")
    assert s.with_rtt(0.05).fingerprint() == s.fingerprint()
    assert s.with_scheme("predictive").fingerprint() != s.fingerprint()


def test_unknown_preset_is_a_clear_error():
    with pytest.raises(SessionError, match="no preset or file"):
        load_session("no-such-session")
