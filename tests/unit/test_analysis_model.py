"""The packet-rate model against a plain 1 kHz simulation of the same linear system.

The reference below steps every site's fast equations tick by tick (eq A.5–A.8, eq 5.5
with the predictor's ZOH taken from scipy's matrix exponential, feedforward of §5.2.2),
with packets queued for n_ij packet periods and held between packets. It shares no code
with the model builder beyond reading the session.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
from scipy.linalg import expm

from cohaptic.analysis.measures import frequency_response, frequency_response_dense
from cohaptic.analysis.model import build_model, step_response
from cohaptic.engine import SessionError, load_session, parse_session

SCHEMES = ("distributed", "predictive", "ff-predictive")


def _env(session, environment):
    if environment == "free":
        return 0.0, session.box.damping_n_s_per_m
    return session.wall.stiffness_n_per_m, session.wall.damping_n_s_per_m


@functools.lru_cache(maxsize=None)
def _predictor_cached(tt, mo, n, bw):
    aug = np.zeros((3, 3))
    aug[0, 1], aug[1, 1], aug[1, 2] = 1.0, -bw / mo, 1.0 / mo
    e = expm(aug * tt)
    ad, bd = e[:2, :2], e[:2, 2]
    p = np.linalg.matrix_power(ad, n)
    q = sum(np.linalg.matrix_power(ad, m) @ bd for m in range(n))
    return p, q


def _predictor(session, n, bw):
    """x̃[k+n] = Ad^n x + Σ_{m<n} Ad^m Bd f (eq 5.5), Ad, Bd from expm of the augmented system."""
    return _predictor_cached(session.links[0].packet_period_s, session.box.mass_kg, n, bw)


def simulate_1khz(session, environment, forcing_site, hand_force, dist_force, n_packets):
    """Direct simulation; returns {(name, site): samples at ticks k·N} for k = 0..n_packets."""
    kw, bw = _env(session, environment)
    tc = session.control_period_s
    nfast = round(session.links[0].packet_period_s / tc)
    ids = session.site_ids
    mo = session.box.mass_kg
    st = {i: dict(xh=0.0, vh=0.0, fd=0.0, xo=0.0, vo=0.0) for i in ids}
    delay = {(i, j): round(session.one_way_delay_s(i, j) / session.packet_period_s(i, j))
             for i in ids for j in session.peers(i)}
    sent = {key: {} for key in delay}          # (i, j) -> {k: packet}
    zero = dict(xh=0.0, vh=0.0, xo=0.0, vo=0.0, ff=0.0)
    held = {i: {j: zero for j in session.peers(i)} for i in ids}
    out = {(n, i): [] for i in ids for n in ("x_h", "v_h", "x_o", "v_o")}

    def copy_force(i, f_dist):
        s, me = st[i], session.site(i)
        f = me.local_stiffness_n_per_m * (s["xh"] - s["xo"]) + me.local_damping_n_s_per_m * (s["vh"] - s["vo"])
        for j in session.peers(i):
            g, r = session.gains(i, j), held[i][j]
            f += session.feedback_gain * (g.user_stiffness_n_per_m * (r["xh"] - s["xo"])
                                          + g.user_damping_n_s_per_m * (r["vh"] - s["vo"]))
            if session.scheme == "ff-predictive":
                f += session.feedforward_gain * r["ff"]
            f += g.copy_stiffness_n_per_m * (r["xo"] - s["xo"]) + g.copy_damping_n_s_per_m * (r["vo"] - s["vo"])
        return f - kw * s["xo"] - bw * s["vo"] + f_dist

    for k in range(n_packets + 1):
        fh = hand_force[k] if k < len(hand_force) else 0.0
        fdist = dist_force[k] if k < len(dist_force) else 0.0
        for i in ids:
            for name, key in (("x_h", "xh"), ("v_h", "vh"), ("x_o", "xo"), ("v_o", "vo")):
                out[(name, i)].append(st[i][key])
            for j in session.peers(i):      # packets arriving now, held for this period
                held[i][j] = sent[(j, i)].get(k - delay[(j, i)], zero)
        for i in ids:                        # packets leaving now
            s, me = st[i], session.site(i)
            f_loc = me.local_stiffness_n_per_m * (s["xh"] - s["xo"]) + me.local_damping_n_s_per_m * (s["vh"] - s["vo"])
            for j in session.peers(i):
                xo, vo = s["xo"], s["vo"]
                if session.scheme != "distributed":
                    p, q = _predictor(session, delay[(i, j)], bw)
                    f_net = copy_force(i, fdist if i == forcing_site else 0.0) + bw * s["vo"]
                    xo, vo = p @ [xo, vo] + q * f_net
                sent[(i, j)][k] = dict(xh=s["xh"], vh=s["vh"], xo=xo, vo=vo, ff=f_loc)
        if k == n_packets:
            break
        for _ in range(nfast):
            new = {}
            for i in ids:
                s, me = st[i], session.site(i)
                mh = me.hand_mass_kg
                fo = copy_force(i, fdist if i == forcing_site else 0.0)
                new[i] = dict(
                    xh=s["xh"] + tc * s["vh"] + tc**2 / (2 * mh) * s["fd"],
                    vh=s["vh"] + tc / mh * s["fd"],
                    fd=(fh if i == forcing_site else 0.0)
                    + me.local_stiffness_n_per_m * (s["xo"] - s["xh"])
                    + me.local_damping_n_s_per_m * (s["vo"] - s["vh"]),
                    xo=s["xo"] + tc * s["vo"] + tc**2 / (2 * mo) * fo,
                    vo=s["vo"] + tc / mo * fo,
                )
            st = new
    return {key: np.array(v) for key, v in out.items()}


def _slow(session, environment, forcing_site, hand_force, dist_force, n_packets):
    m = build_model(session, environment=environment, hand_force_at=forcing_site,
                    disturbance_at=forcing_site)
    x = np.zeros(m.A.shape[0])
    ys = []
    for k in range(n_packets + 1):
        ys.append(m.C @ x)
        w = np.zeros(len(m.inputs))
        w[m.input_index("f_hand", forcing_site)] = hand_force[k]
        w[m.input_index("f_dist", forcing_site)] = dist_force[k]
        x = m.A @ x + m.B @ w
    ys = np.array(ys)
    return {out: ys[:, r] for r, out in enumerate(m.outputs)}


def _star_three_user():
    doc = load_session("three-user").to_dict()
    doc["topology"], doc["hub"] = "star", 1
    doc["links"] = [ln for ln in doc["links"] if 1 in ln["sites"]]
    return parse_session(doc)


@pytest.mark.parametrize("scheme", SCHEMES)
@pytest.mark.parametrize("preset,environment", [("two-user-ff-prediction", "free"),
                                                ("two-user-no-prediction", "contact"),
                                                ("three-user", "free"),
                                                ("three-user", "contact")])
def test_slow_model_matches_direct_1khz_simulation(preset, environment, scheme):
    session = load_session(preset).with_scheme(scheme)
    _check_against_direct(session, environment)


@pytest.mark.parametrize("scheme", SCHEMES)
def test_star_topology_matches_direct_simulation(scheme):
    _check_against_direct(_star_three_user().with_scheme(scheme), "contact")


def _check_against_direct(session, environment, n_packets=60):
    rng = np.random.default_rng(7)
    u = max(session.site_ids)
    fh = rng.normal(size=n_packets + 1)          # held over each packet period
    fdist = 0.3 * rng.normal(size=n_packets + 1)
    ref = simulate_1khz(session, environment, u, fh, fdist, n_packets)
    got = _slow(session, environment, u, fh, fdist, n_packets)
    scale = max(np.max(np.abs(v)) for v in ref.values())
    assert scale > 1e-6  # the run actually moved
    for key, r in ref.items():
        assert np.max(np.abs(got[key] - r)) <= 1e-10 * scale, key


def test_step_response_follows_the_documented_tick_convention():
    s = load_session("two-user-ff-prediction")
    r = step_response(s, forcing_site=2, force_n=2.0, n_packets=40)
    ref = simulate_1khz(s, "free", 2, np.full(41, 2.0), np.zeros(41), 40)
    assert r["x_h"][2][0] == 0.0
    for i in (1, 2):
        np.testing.assert_allclose(r["x_h"][i], ref[("x_h", i)], rtol=0, atol=1e-12)
        np.testing.assert_allclose(r["x_o"][i], ref[("x_o", i)], rtol=0, atol=1e-12)
    # the remote copy starts moving only once the first packet from site 2 arrives (n = 11)
    assert np.all(r["x_o"][1][:12] == 0.0) and r["x_o"][1][13] != 0.0


def test_structured_frequency_response_equals_dense_resolvent():
    for preset in ("two-user-prediction", "three-user"):
        s = load_session(preset)
        for coupled in (None, [3 if preset == "three-user" else 2], []):
            m = build_model(s, environment="contact", coupled=coupled,
                            hand_force_at=None if not coupled else coupled[0],
                            disturbance_at=max(s.site_ids))
            om = np.array([0.05, 1.0, 7.0, 60.0])
            dense = frequency_response_dense(m, om)
            np.testing.assert_allclose(frequency_response(m, om), dense,
                                       rtol=1e-9, atol=1e-12 * np.abs(dense).max())


def test_dc_gain_in_contact_follows_the_static_balance():
    """At z = 1 (F = 1 N on hand 2, only user 2 coupled, feedforward scheme) the static
    force balance: hand 2: F = k22(x_h − x2); copy 2: F − kw·x2 + ko(x1 − x2) = 0;
    copy 1: kff·F + k12(x_h − x1) − kw·x1 + ko(x2 − x1) = 0."""
    s = load_session("two-user-ff-prediction")
    m = build_model(s, environment="contact", coupled=[2], hand_force_at=2)
    g0 = frequency_response(m, np.array([0.0]))[0, :, 0].real
    kw, ko, kff, k22, k12 = 1000.0, 35.5, 0.5, 1999.0, 9.8
    # unknowns x_h, x1, x2
    a = np.array([[k22, 0.0, -k22],
                  [0.0, ko, -kw - ko],
                  [k12, -k12 - kw - ko, ko]])
    xh, x1, x2 = np.linalg.solve(a, [1.0, -1.0, -kff])
    assert g0[m.output_index("x_h", 2)] == pytest.approx(xh, rel=1e-9)
    assert g0[m.output_index("x_o", 1)] == pytest.approx(x1, rel=1e-9)
    assert g0[m.output_index("x_o", 2)] == pytest.approx(x2, rel=1e-9)


def test_delay_that_is_not_whole_packets_is_refused():
    s = load_session("two-user-prediction").with_rtt(0.140)
    with pytest.raises(SessionError, match="not a whole number of packet periods"):
        build_model(s)


def test_centralized_disturbance_acts_on_the_hubs_box():
    s = load_session("two-user-prediction").with_scheme("centralized")
    assert build_model(s, coupled=[], disturbance_at=s.hub_id).inputs == [("f_dist", s.hub_id)]
    with pytest.raises(SessionError, match="one box"):
        build_model(s, coupled=[], disturbance_at=2)
