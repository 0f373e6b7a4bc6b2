"""The perceptual deadband against a closed form (packets for a ramp), and the force
predictors against known signals (exact under the force they model)."""

from __future__ import annotations

import dataclasses
import math

import pytest

from cohaptic.engine import load_session
from cohaptic.engine.deadband import DeadbandConfig, DeadbandSender, reconstruct
from cohaptic.engine.force_predictor import (ForceTrend, predict_coupled_axis,
                                             predict_ramp_axis)
from cohaptic.engine.predictor import predict_axis
from cohaptic.engine.simulator import run_scenario

Z = (0.0, 0.0, 0.0)


def _count_ramp_packets(fraction: float, slope_n_per_s: float, force0: float, duration_s: float,
                        period_s: float, heartbeat_s: float) -> int:
    """Drive a sender with a force ramp f(t) = f0 + s·t (only the feedforward force moves)."""
    cfg = DeadbandConfig(fraction=fraction, velocity_adaptive=False, floor_n=0.0,
                         max_interval_s=heartbeat_s)
    snd = DeadbandSender(cfg, copy_k=0.0, copy_b=0.0, user_k=0.0, user_b=0.0, kfb=1.0, kff=1.0)
    n = round(duration_s / period_s)
    for k in range(n + 1):
        t = k * period_s
        f = force0 + slope_n_per_s * t
        snd.should_send(t, Z, Z, Z, Z, (f, 0.0, 0.0), felt_force_n=f)
    return snd.sent


def test_deadband_packet_count_for_a_ramp_matches_the_closed_form():
    """Weber's law on a growing force: a packet goes out when f > (1 + k)·f_last, so the
    sent values are f0·(1 + k)^m (to within one period) and the count over [0, T] is
    1 + ⌊ln(f(T)/f0) / ln(1 + k)⌋. Heartbeat off (longer than the run)."""
    f0, s, T, period = 1.0, 2.0, 2.0, 1e-4
    for k in (0.05, 0.1, 0.2):
        closed = 1 + math.floor(math.log((f0 + s * T) / f0) / math.log(1.0 + k))
        got = _count_ramp_packets(k, s, f0, T, period, heartbeat_s=10.0)
        assert abs(got - closed) <= 1, (k, got, closed)


def test_deadband_heartbeat_bounds_the_silence():
    """A constant force sends only the heartbeats, every ⌈interval / period⌉ periods:
    1 + ⌊T / (⌈interval / period⌉·period)⌋ packets (10 for 1 s at 8 ms, 100 ms)."""
    T, period, interval = 1.0, 0.008, 0.1
    every = math.ceil(interval / period - 1e-9) * period
    assert _count_ramp_packets(0.1, 0.0, 1.0, T, period, heartbeat_s=interval) == \
        1 + math.floor(T / every + 1e-9)


def test_receiver_reconstruction_is_the_senders_model():
    cfg = DeadbandConfig(fraction=0.1, max_extrapolation_s=0.2)
    assert reconstruct((1.0, 0.0, 0.0), (2.0, 0.0, 0.0), 0.05, cfg) == pytest.approx((1.1, 0.0, 0.0))
    assert reconstruct((1.0, 0.0, 0.0), (2.0, 0.0, 0.0), 1.0, cfg) == pytest.approx((1.4, 0.0, 0.0))
    hold = dataclasses.replace(cfg, receiver="hold")
    assert reconstruct((1.0, 0.0, 0.0), (2.0, 0.0, 0.0), 0.05, hold) == (1.0, 0.0, 0.0)


def test_deadband_saves_most_packets_for_little_discrepancy():
    """Two-user FF + prediction, push-to-wall, 6 s: at 10 % at least 70 % fewer packets
    and the RMS discrepancy within 10 % of every-packet."""
    base = load_session("two-user-ff-prediction")
    full = run_scenario(base, "push-to-wall", duration_s=6.0)
    db = run_scenario(base.replace(deadband=dataclasses.replace(base.deadband, fraction=0.1)),
                      "push-to-wall", duration_s=6.0)
    saved = 1.0 - db.summary()["packets_sent"] / full.summary()["packets_sent"]
    assert saved >= 0.7
    assert db.metrics.stable
    assert db.metrics.rms_discrepancy_m <= 1.1 * full.metrics.rms_discrepancy_m


def _integrate(x, v, force_of_t, *, m, b, k=0.0, x_rest=0.0, tau, steps=200_000):
    """Reference: the mass-damper(-spring) ODE by classical RK4, written independently."""
    h = tau / steps

    def acc(t, x, v):
        return (force_of_t(t) - b * v - k * (x - x_rest)) / m

    t = 0.0
    for _ in range(steps):
        k1x, k1v = v, acc(t, x, v)
        k2x, k2v = v + 0.5 * h * k1v, acc(t + 0.5 * h, x + 0.5 * h * k1x, v + 0.5 * h * k1v)
        k3x, k3v = v + 0.5 * h * k2v, acc(t + 0.5 * h, x + 0.5 * h * k2x, v + 0.5 * h * k2v)
        k4x, k4v = v + h * k3v, acc(t + h, x + h * k3x, v + h * k3v)
        x += h / 6 * (k1x + 2 * k2x + 2 * k3x + k4x)
        v += h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        t += h
    return x, v


@pytest.mark.parametrize("b", [0.0, 1.0, 11.0])
def test_ramp_predictor_is_exact_under_a_ramp_force(b):
    m, tau, f0, fdot = 0.4, 0.352, 0.7, -3.0
    ref = _integrate(0.01, 0.05, lambda t: f0 + fdot * t, m=m, b=b, tau=tau, steps=20_000)
    got = predict_ramp_axis(0.01, 0.05, f0, fdot, mass_kg=m, damping_n_s_per_m=b, horizon_s=tau)
    const = predict_axis(0.01, 0.05, f0, mass_kg=m, damping_n_s_per_m=b, horizon_s=tau)
    assert got == pytest.approx(ref, rel=1e-7, abs=1e-10)
    assert abs(const[0] - ref[0]) > 1e3 * abs(got[0] - ref[0])   # the held force is far off


def test_coupled_predictor_is_exact_for_a_copy_on_its_couplers():
    """Copy on a coupler spring K (damping B) toward a still remote copy at x_r: the force
    at the send instant is f0 = K(x_r − x) − B·v + f_ext; the predictor must follow the
    spring, where eq 5.5's held force overshoots."""
    m, b, K, B, tau = 0.4, 1.0, 35.5, 0.7, 0.352
    x, v, xr, fext = 0.0, 0.02, 0.03, 0.2
    f0 = K * (xr - x) - B * v + fext
    ref = _integrate(x, v, lambda t: fext, m=m, b=b + B, k=K, x_rest=xr, tau=tau, steps=20_000)
    got = predict_coupled_axis(x, v, f0, mass_kg=m, damping_n_s_per_m=b,
                               coupler_stiffness_n_per_m=K, coupler_damping_n_s_per_m=B,
                               horizon_s=tau)
    assert got == pytest.approx(ref, rel=1e-7, abs=1e-10)
    held = predict_axis(x, v, f0, mass_kg=m, damping_n_s_per_m=b, horizon_s=tau)
    assert abs(held[0] - ref[0]) > 0.02                          # centimetres of over-prediction


def test_force_trend_recovers_a_linear_slope():
    tr = ForceTrend(8, 1e-3)
    for k in range(20):
        tr.push([1.0 + 5.0 * k * 1e-3, -2.0 * k * 1e-3, 0.0])
    assert tr.slope() == pytest.approx([5.0, -2.0, 0.0])


def test_coupled_predictor_follows_a_moving_target_exactly():
    """The couplers pull toward a target moving at u (a hand or a remote copy in motion):
    m x'' = f_ext − b·x' + K·(x_r + u·τ − x) + B·(u − x'); checked by RK4."""
    m, b, K, B, tau, u = 0.4, 1.0, 2035.0, 25.0, 0.352, 0.08
    x, v, xr, fext = 0.001, 0.05, 0.0, 0.3
    f0 = K * (xr - x) + B * (u - v) + fext
    h = tau / 20_000

    xx, vv, t = x, v, 0.0
    def acc(t, xx, vv):
        return (fext - b * vv + K * (xr + u * t - xx) + B * (u - vv)) / m
    for _ in range(20_000):                     # RK4, ω·h ≈ 1e-3 for the stiff spring
        k1x, k1v = vv, acc(t, xx, vv)
        k2x, k2v = vv + 0.5 * h * k1v, acc(t + 0.5 * h, xx + 0.5 * h * k1x, vv + 0.5 * h * k1v)
        k3x, k3v = vv + 0.5 * h * k2v, acc(t + 0.5 * h, xx + 0.5 * h * k2x, vv + 0.5 * h * k2v)
        k4x, k4v = vv + h * k3v, acc(t + h, xx + h * k3x, vv + h * k3v)
        xx += h / 6 * (k1x + 2 * k2x + 2 * k3x + k4x)
        vv += h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        t += h
    got = predict_coupled_axis(x, v, f0, mass_kg=m, damping_n_s_per_m=b,
                               coupler_stiffness_n_per_m=K, coupler_damping_n_s_per_m=B,
                               target_drift_n_per_s=K * u, horizon_s=tau)
    assert got == pytest.approx((xx, vv), rel=1e-6, abs=1e-9)
