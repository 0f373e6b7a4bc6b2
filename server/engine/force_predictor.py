"""A better force model for the n-step predictor (thesis 9.2: "a better predictor than
constant force"): the net force on the copy extrapolated linearly over the horizon.

Eq 5.5 holds the net force f at the send instant constant for the whole horizon. While
the users push and the couplers pull, f changes, and over 88 ms (or four times that) the
held force is the predictor's largest error. Here f(τ) = f₀ + ḟ·τ, with ḟ the least-squares
slope of the last ``window`` control-period samples of f (one packet period: recent, and
averaging the 1 kHz steps). The mass-damper under a ramp force has a closed form
(a = b/m; e, g, h as in :mod:`.predictor`, q = (τ²/2 − h)/a):

    v(τ) = v·e + (f₀·g + ḟ·h)/m,    x(τ) = x + v·g + (f₀·h + ḟ·q)/m

and for b → 0 the limits x + vτ + f₀τ²/2m + ḟτ³/6m. Measured in ``docs/beyond.md``.
"""

from __future__ import annotations

import math
from collections import deque

from .predictor import _phi

__all__ = ["ForceTrend", "predict_ramp_axis", "predict_ramp"]


def _q(a: float, tau: float, h: float) -> float:
    """(τ²/2 − h)/a, stable as a → 0 (series τ³/6·(1 − aτ/4))."""
    at = a * tau
    if at < 1e-4:
        return tau ** 3 / 6.0 * (1.0 - 0.25 * at)
    return (0.5 * tau * tau - h) / a


def predict_ramp_axis(x: float, v: float, f0: float, fdot: float, *, mass_kg: float,
                      damping_n_s_per_m: float, horizon_s: float) -> tuple[float, float]:
    """Position and velocity ``horizon_s`` ahead under f(τ) = f0 + fdot·τ (no −b·v in f)."""
    if horizon_s <= 0.0:
        return x, v
    a = damping_n_s_per_m / mass_kg
    e, g, h = _phi(a, horizon_s)
    q = _q(a, horizon_s, h)
    return (x + v * g + (f0 * h + fdot * q) / mass_kg,
            v * e + (f0 * g + fdot * h) / mass_kg)


def predict_ramp(pos: list[float], vel: list[float], force: list[float], fdot: list[float], *,
                 mass_kg: float, damping_n_s_per_m: tuple[float, float, float], horizon_s: float,
                 out_pos: list[float], out_vel: list[float]) -> None:
    """Per-axis :func:`predict_ramp_axis` into ``out_pos``/``out_vel``."""
    for a in range(3):
        out_pos[a], out_vel[a] = predict_ramp_axis(
            pos[a], vel[a], force[a], fdot[a], mass_kg=mass_kg,
            damping_n_s_per_m=damping_n_s_per_m[a], horizon_s=horizon_s)


class ForceTrend:
    """Least-squares slope of the last ``window`` force samples, one per control period."""

    def __init__(self, window: int, dt_s: float) -> None:
        if window < 2:
            raise ValueError(f"window must be >= 2 samples, got {window}")
        self.window = window
        self.dt = dt_s
        self._buf: deque[tuple[float, float, float]] = deque(maxlen=window)
        n = window
        # Σ (t_k − t̄)² for t_k = k·dt, k = 0..n−1
        self._sxx = dt_s * dt_s * n * (n * n - 1) / 12.0

    def push(self, f: list[float]) -> None:
        self._buf.append((f[0], f[1], f[2]))

    def slope(self) -> list[float]:
        """ḟ per axis (N/s); zero until the window is full."""
        buf = self._buf
        n = len(buf)
        if n < self.window:
            return [0.0, 0.0, 0.0]
        tbar = 0.5 * (n - 1)
        out = [0.0, 0.0, 0.0]
        for k, f in enumerate(buf):
            w = (k - tbar) * self.dt
            out[0] += w * f[0]
            out[1] += w * f[1]
            out[2] += w * f[2]
        s = self._sxx
        return [out[0] / s, out[1] / s, out[2] / s] if math.isfinite(s) and s > 0 else out


def _expm2(a11: float, a12: float, a21: float, a22: float, tau: float) -> tuple[float, float, float, float]:
    """exp(A·τ) of a real 2×2 matrix (Putzer: e^{sτ}[c·I + s'·(A − sI)])."""
    s = 0.5 * (a11 + a22)
    disc = s * s - (a11 * a22 - a12 * a21)
    if disc > 1e-12:
        q = math.sqrt(disc)
        c, sh = math.cosh(q * tau), math.sinh(q * tau) / q
    elif disc < -1e-12:
        q = math.sqrt(-disc)
        c, sh = math.cos(q * tau), math.sin(q * tau) / q
    else:
        c, sh = 1.0, tau
    e = math.exp(s * tau)
    return (e * (c + sh * (a11 - s)), e * sh * a12, e * sh * a21, e * (c + sh * (a22 - s)))


def predict_coupled_axis(x: float, v: float, f0: float, *, mass_kg: float, damping_n_s_per_m: float,
                         coupler_stiffness_n_per_m: float, coupler_damping_n_s_per_m: float,
                         target_drift_n_per_s: float = 0.0,
                         horizon_s: float) -> tuple[float, float]:
    """Eq 5.5 with the couplers' force following the copy over the horizon.

    The couplers (total stiffness K, damping B) pull toward targets that move on at their
    current velocities u_c: f(τ) = f0 − K·(x(τ) − x) − B·(v(τ) − v) + Q·τ with
    Q = Σ K_c·u_c (``target_drift_n_per_s``). The copy is then a mass-spring-damper under
    P + Q·τ (P = f0 + K·x + B·v): the particular solution x_p = α + γτ (γ = Q/K,
    α = (P − (b + B)·γ)/K) plus the free response of x − x_p, solved exactly."""
    k, bc = coupler_stiffness_n_per_m, coupler_damping_n_s_per_m
    if horizon_s <= 0.0:
        return x, v
    bt = damping_n_s_per_m + bc
    if k <= 1e-9:
        return predict_ramp_axis(x, v, f0 + bc * v, target_drift_n_per_s, mass_kg=mass_kg,
                                 damping_n_s_per_m=bt, horizon_s=horizon_s)
    gamma = target_drift_n_per_s / k
    alpha = (f0 + k * x + bc * v - bt * gamma) / k
    e0, de0 = x - alpha, v - gamma
    p11, p12, p21, p22 = _expm2(0.0, 1.0, -k / mass_kg, -bt / mass_kg, horizon_s)
    return (alpha + gamma * horizon_s + p11 * e0 + p12 * de0, gamma + p21 * e0 + p22 * de0)


def predict_coupled(pos: list[float], vel: list[float], force: list[float], *, mass_kg: float,
                    damping_n_s_per_m: tuple[float, float, float],
                    springs: tuple[list[float], list[float], list[float]], horizon_s: float,
                    out_pos: list[float], out_vel: list[float]) -> None:
    """Per-axis :func:`predict_coupled_axis`; ``springs`` = (K, B, Q) per axis."""
    ks, bs, qs = springs
    for a in range(3):
        out_pos[a], out_vel[a] = predict_coupled_axis(
            pos[a], vel[a], force[a], mass_kg=mass_kg, damping_n_s_per_m=damping_n_s_per_m[a],
            coupler_stiffness_n_per_m=ks[a], coupler_damping_n_s_per_m=bs[a],
            target_drift_n_per_s=qs[a], horizon_s=horizon_s)
