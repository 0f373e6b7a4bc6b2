"""The engine in its linear configuration against the thesis's linear model (Ch 3.3, Appendix A).

With ``grasp`` couplers, pure-mass (linear) users and no force limit, every site's VE is
the linear multi-rate system of Appendix A. This test writes that system down a second
time, directly from Appendix A's equations in a common 1-D frame (array code, no engine
import), and steps both tick by tick from rest under a force step on one user's hand.
They must agree to rounding, for every scheme, 2 and 3 sites.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cohaptic.engine import load_session
from cohaptic.engine.simulator import Simulator
from cohaptic.engine.users import HandCommand

FORCE_N = 0.2   # small enough that the box stays well inside the runaway guard radius


@dataclasses.dataclass(frozen=True)
class StepBehaviour:
    force_n: float

    def command(self, t_s: float) -> HandCommand:
        return HandCommand((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, self.force_n, 0.0))


def reference_model(session, forcing_site: int, n_ticks: int) -> dict[str, np.ndarray]:
    """Digest §2–§4 stepped at Tc, along one axis, from rest.

    Returns x_h, x_o of every site (rows = ticks 1..n_ticks, cols = session site order).
    """
    ids = list(session.site_ids)
    n = len(ids)
    T = session.control_period_s
    mo, b_box = session.box.mass_kg, session.box.damping_n_s_per_m
    mh = np.array([session.site(i).hand_mass_kg for i in ids])
    k_loc = np.array([session.site(i).local_stiffness_n_per_m for i in ids])
    b_loc = np.array([session.site(i).local_damping_n_s_per_m for i in ids])
    K = np.zeros((n, n)); B = np.zeros((n, n)); KO = np.zeros((n, n)); BO = np.zeros((n, n))
    delay = np.zeros((n, n), dtype=int); period = np.ones((n, n), dtype=int)
    linked = np.zeros((n, n), dtype=bool)
    for a, i in enumerate(ids):
        for c, j in enumerate(ids):
            if i != j and session.has_link(i, j):
                g = session.gains(i, j)
                linked[a, c] = True
                K[a, c], B[a, c] = g.user_stiffness_n_per_m, g.user_damping_n_s_per_m
                KO[a, c], BO[a, c] = g.copy_stiffness_n_per_m, g.copy_damping_n_s_per_m
                delay[a, c] = round(session.one_way_delay_s(j, i) / T)    # j -> i
                period[a, c] = round(session.packet_period_s(i, j) / T)
    kfb = session.feedback_gain
    kff = session.feedforward_gain if session.scheme == "ff-predictive" else 0.0
    predictive = session.scheme in ("predictive", "ff-predictive")

    # ZOH model of the copy at step T (mass mo, damping b_box) for the n-step predictor
    # (eq 5.3-5.5), built from the matrix exponential of the augmented system.
    from scipy.linalg import expm

    M = np.zeros((3, 3)); M[0, 1] = 1.0; M[1, 1] = -b_box / mo; M[1, 2] = 1.0 / mo
    E = expm(M * T); Ad, Bd = E[:2, :2], E[:2, 2]

    def predict(x, v, f, steps):
        s = np.array([x, v]); acc = np.zeros(2); P = np.eye(2)
        for _ in range(steps):
            acc = acc + P @ Bd
            P = Ad @ P
        out = P @ s + acc * f
        return out[0], out[1]

    xh = np.zeros(n); vh = np.zeros(n); xo = np.zeros(n); vo = np.zeros(n)
    fd = np.zeros(n)                        # the hand's one-sample delayed force (eq A.6)
    # what site a holds from site c: (xh, vh, xo, vo, f_ff), and the packets in flight
    held = np.zeros((n, n, 5))
    flight: list[tuple[int, int, int, np.ndarray]] = []
    rows_h, rows_o = [], []
    u = ids.index(forcing_site)
    for k in range(n_ticks):
        for item in [f for f in flight if f[0] <= k]:
            held[item[1], item[2]] = item[3]
            flight.remove(item)
        f_local = k_loc * (xh - xo) + b_loc * (vh - vo)
        f_obj = f_local.copy()
        for a in range(n):
            for c in range(n):
                if not linked[a, c]:
                    continue
                hx, hv, ox, ov, ff = held[a, c]
                f_obj[a] += kfb * (K[a, c] * (hx - xo[a]) + B[a, c] * (hv - vo[a])) + kff * ff
                f_obj[a] += KO[a, c] * (ox - xo[a]) + BO[a, c] * (ov - vo[a])
        for a in range(n):
            for c in range(n):
                if linked[a, c] and k % period[a, c] == 0:
                    sx, sv = xo[a], vo[a]
                    if predictive:
                        sx, sv = predict(xo[a], vo[a], f_obj[a], delay[c, a])
                    flight.append((k + delay[c, a], c, a,
                                   np.array([xh[a], vh[a], sx, sv, f_local[a]])))
        f_net = f_obj - b_box * vo
        xo, vo = xo + T * vo + T * T / (2 * mo) * f_net, vo + T / mo * f_net
        xh, vh = xh + T * vh + T * T / (2 * mh) * fd, vh + T / mh * fd
        exo = np.zeros(n); exo[u] = FORCE_N
        fd = exo - f_local                     # f_d[k+1] = f_h[k] + k(x_o - x_h) + b(...)
        rows_h.append(xh.copy()); rows_o.append(xo.copy())
    return {"x_h": np.array(rows_h), "x_o": np.array(rows_o)}


def linear_session(name: str, scheme: str | None = None):
    s = load_session(name)
    if scheme:
        s = s.with_scheme(scheme)
    sites = tuple(dataclasses.replace(x, max_force_n=1e9) for x in s.sites)
    return s.replace(interaction="grasp", sites=sites)


@pytest.mark.parametrize("preset, scheme", [
    ("two-user-no-prediction", None),
    ("two-user-prediction", None),
    ("two-user-ff-prediction", None),
    ("three-user", "distributed"),
    ("three-user", "predictive"),
    ("three-user", None),
])
def test_engine_matches_linear_model_under_a_force_step(preset, scheme):
    session = linear_session(preset, scheme)
    forcing = session.site_ids[-1]
    behaviours = {i: StepBehaviour(FORCE_N if i == forcing else 0.0) for i in session.site_ids}
    sim = Simulator(session, behaviours, user_model="linear",
                    hand_start={i: (0.0, 0.0, 0.0) for i in session.site_ids})
    n_ticks = 1500
    trace = sim.run(n_ticks * session.control_period_s)
    ref = reference_model(session, forcing, n_ticks)
    for c, i in enumerate(session.site_ids):
        eng_o = trace.positions("box", i)[:, 1]
        eng_h = trace.positions("hip", i)[:, 1]
        scale = np.abs(ref["x_o"]).max()
        assert scale > 1e-3                               # the step really moved things
        np.testing.assert_allclose(eng_o, ref["x_o"][:, c], atol=1e-10 * max(1.0, scale), rtol=0)
        np.testing.assert_allclose(eng_h, ref["x_h"][:, c], atol=1e-10 * max(1.0, scale), rtol=0)
        # planar session: nothing leaves the pushed axis
        assert np.abs(trace.positions("box", i)[:, [0, 2]]).max() == 0.0
