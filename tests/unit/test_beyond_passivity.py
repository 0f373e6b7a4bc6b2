"""The passivity backstop (TDPA) checked against energy: the observer's energy is the
integral of the port powers, the controller never lets the observed network generate
energy, and it removes the divergence of the four-times delays."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest

from cohaptic.engine import SessionError, load_session, parse_session, session_to_toml
from cohaptic.engine.packet import PeerPacket
from cohaptic.engine.passivity import CouplerPassivity, PassivityConfig
from cohaptic.engine.scenarios import face_contact, make_behaviours
from cohaptic.engine.simulator import Simulator, run_scenario

import tomllib


def _with_passivity(s, on=True, **kw):
    return s.replace(passivity=dataclasses.replace(s.passivity, enabled=on, **kw))


def test_observer_energy_is_the_integral_of_the_port_powers():
    """Σ over a run of (coupler force on the copy · copy velocity)·Tc, recomputed here
    from the site's outputs, equals what the two observers of each link hold (out − in)."""
    s = _with_passivity(load_session("two-user-ff-prediction").with_delay_scale(4))
    sim = Simulator(s, make_behaviours("push-together", s),
                    grasp_offsets={i: face_contact(s, i).offset_m for i in s.site_ids})
    site = sim.sites[1]
    delivered = 0.0
    for _ in range(1500):
        v = list(site.box_vel)                  # the state at k, used by tick k's forces
        sim.step()
        f = site.peer_force[2]
        delivered += (f[0] * v[0] + f[1] * v[1] + f[2] * v[2]) * s.control_period_s
    p = site.passivity
    observed = -(p.copy[2].port.net_j + p.user[2].port.net_j)
    assert p.dissipated_j > 0.0                 # the controller did act in this run
    assert observed == pytest.approx(delivered, rel=1e-9, abs=1e-12)


def test_an_active_element_is_made_passive_by_exactly_its_own_generation():
    """A negative damper f = +c·v at constant v generates c·v² W; the variable damper must
    come out at β = c (net force zero) and the observed energy must never go negative."""
    c, v, dt = 3.0, (0.0, 0.2, 0.0), 1e-3
    obs = CouplerPassivity()
    for _ in range(100):
        f = [c * v[0], c * v[1], c * v[2]]
        obs.correct(f, list(v), 0.0, dt, max_damping=1e3)
        assert obs.port.net_j >= -1e-15
        assert obs.beta == pytest.approx(c)
        assert f[1] == pytest.approx(0.0, abs=1e-12)
    assert obs.dissipated_j == pytest.approx(100 * c * 0.04 * dt)


def test_remote_energy_is_credit_and_the_damper_is_capped():
    """Energy the other port took in may come out here undamped; beyond it, the damper
    takes the deficit, up to its cap."""
    obs = CouplerPassivity()
    f = [0.0, 1.0, 0.0]
    obs.correct(f, [0.0, 0.1, 0.0], 1.0, 1e-3, max_damping=50.0)   # 0.1 mJ out of 1 J credit
    assert obs.beta == 0.0 and f[1] == 1.0
    f = [0.0, 1.0, 0.0]
    obs.correct(f, [0.0, 0.1, 0.0], -1.0, 1e-3, max_damping=50.0)  # deep deficit
    assert obs.beta == 50.0 and f[1] == pytest.approx(1.0 - 50.0 * 0.1)


def test_packet_carries_the_energies():
    p = PeerPacket(2, 5, 0.04, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3,
                   energy=(0.5, 0.25, 1.5, 0.125))
    assert PeerPacket.from_bytes(p.to_bytes()).energy == (0.5, 0.25, 1.5, 0.125)


def test_session_option_parses_round_trips_and_leaves_defaults_alone():
    base = load_session("three-user")
    doc = tomllib.loads(session_to_toml(base))
    assert "passivity" not in doc and "deadband" not in doc     # defaults write as before
    on = parse_session({**doc, "passivity": {"enabled": True, "max_damping_n_s_per_m": 80.0}})
    assert on.passivity == PassivityConfig(enabled=True, max_damping_n_s_per_m=80.0)
    assert on.fingerprint() != base.fingerprint()                # both ends must agree
    assert parse_session(tomllib.loads(session_to_toml(on))) == on
    with pytest.raises(SessionError, match="passivity.enabled"):
        parse_session({**doc, "passivity": {"enabled": "yes"}})
    with pytest.raises(SessionError, match="passivity.bogus"):
        parse_session({**doc, "passivity": {"bogus": 1}})


def test_delay_scale_multiplies_every_link_and_keeps_gains():
    s = load_session("three-user")
    s4 = s.with_delay_scale(4)
    for a, b in zip(s.links, s4.links):
        assert b.forward.one_way_delay_s == pytest.approx(4 * a.forward.one_way_delay_s)
        assert b.gains_at_a == a.gains_at_b or b.gains_at_a == a.gains_at_a
    with pytest.raises(SessionError):
        s.with_delay_scale(-1)


def test_four_times_delay_diverges_without_and_holds_with_the_backstop():
    """Two-user FF + prediction against the wall, delays ×4 (352 ms one way), 6 s."""
    s = load_session("two-user-ff-prediction").with_delay_scale(4).replace(force_predictor="coupled")
    off = run_scenario(s, "push-to-wall", duration_s=6.0)
    on = run_scenario(_with_passivity(s), "push-to-wall", duration_s=6.0)
    assert sum(off.guard_trips.values()) > 0 and not off.metrics.stable
    assert sum(on.guard_trips.values()) == 0 and on.metrics.stable
    assert on.passivity_dissipated_j > 0.0


def test_simulate_json_reports_packets_and_dissipation(capsys):
    from cohaptic.cli import main

    assert main(["simulate", "--session", "two-user-prediction", "--scenario", "single-push",
                 "--duration-s", "0.5", "--passivity", "on", "--delay-scale", "2", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["packets_sent"] == 2 * 63           # two directions, one packet per 8 ms from t = 0
    assert d["rtt_ms"]["1-2"] == pytest.approx(352.0)
    assert math.isfinite(d["passivity_dissipated_j"]) and d["passivity_dissipated_j"] >= 0.0


def test_deadband_and_predictor_options_are_validated():
    doc = tomllib.loads(session_to_toml(load_session("two-user-prediction")))
    s = parse_session({**doc, "deadband": {"fraction": 0.1, "receiver": "hold"},
                       "force_predictor": "coupled"})
    assert (s.deadband.fraction, s.deadband.receiver, s.force_predictor) == (0.1, "hold", "coupled")
    assert parse_session(tomllib.loads(session_to_toml(s))) == s
    for bad, field in (({"deadband": {"fraction": 1.5}}, "deadband.fraction"),
                       ({"deadband": {"receiver": "guess"}}, "deadband.receiver"),
                       ({"deadband": {"max_interval_s": 0}}, "deadband.max_interval_s"),
                       ({"force_predictor": "psychic"}, "force_predictor")):
        with pytest.raises(SessionError, match=field):
            parse_session({**doc, **bad})
