"""Engine physics against closed forms: free box, wall penetration, onset impulse,
predictor, and the energy behaviour of the ZOH integration."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.linalg import expm

from cohaptic.engine import PairGains, load_session
from cohaptic.engine.integrator import zoh_step_1d
from cohaptic.engine.packet import PeerPacket
from cohaptic.engine.predictor import predict_axis
from cohaptic.engine.environment import SiteVE

Z = (0.0, 0.0, 0.0)


def isolated(preset: str = "two-user-ff-prediction", **changes):
    """A session whose copies do not couple (all link gains zero), so one site's box
    sees only its own user, the wall and whatever the test injects."""
    s = load_session(preset)
    zero = PairGains(0.0, 0.0, 0.0, 0.0)
    links = tuple(dataclasses.replace(ln, gains_at_a=zero, gains_at_b=zero) for ln in s.links)
    return s.replace(links=links, **changes)


def feed_force(site: SiteVE, peer: int, force_y: float, seq: int) -> None:
    """Inject a constant force on the copy through the feedforward path (eq 5.8):
    the peer 'reports' an interaction force f; the copy receives kff·f."""
    kff = site.session.feedforward_gain
    # The fake peer's copy sits where ours is (the copy coupler is zero anyway): a
    # remote copy far away would rightly trip the sync guard.
    here = tuple(site.box_pos)
    packet = PeerPacket(peer, seq, site.time_s, (0.5, 0.0, 0.0), Z, here, tuple(site.box_vel),
                        interaction_force=(0.0, force_y / kff, 0.0))
    if site.links[peer].packet is None:
        site.links[peer].seed(packet, site.time_s)       # a link already faded in
    else:
        site.receive(packet)


def test_free_box_under_constant_force_follows_the_mass_damper_solution():
    s = isolated()
    m, b, T, F = s.box.mass_kg, s.box.damping_n_s_per_m, s.control_period_s, 0.2  # stays < 0.5 m
    site = SiteVE(s, 1, hip_pos=(0.5, 0.0, 0.0))          # hand far from the box
    n = 2000
    ys, vs = [], []
    for k in range(n):
        if k % 8 == 0:
            feed_force(site, 2, F, k + 1)
        site.step()
        ys.append(site.box_pos[1]); vs.append(site.box_vel[1])
    t = np.arange(1, n + 1) * T
    # Discrete closed form of the ZOH recursion: v_k = F/b (1 - (1 - T b/m)^k).
    q = 1.0 - T * b / m
    np.testing.assert_allclose(vs, F / b * (1 - q ** np.arange(1, n + 1)), rtol=1e-9)
    # Continuous mass-damper: v = F/b (1 - e^{-bt/m}), x = F/b (t - m/b (1 - e^{-bt/m})).
    v_c = F / b * (1 - np.exp(-b * t / m))
    x_c = F / b * (t - m / b * (1 - np.exp(-b * t / m)))
    np.testing.assert_allclose(vs, v_c, rtol=2e-3)
    np.testing.assert_allclose(ys, x_c, rtol=2e-3, atol=1e-6)


@pytest.mark.parametrize("force_n", [1.0, 4.0])
def test_resting_wall_penetration_is_force_over_stiffness(force_n):
    s = isolated()
    site = SiteVE(s, 1, hip_pos=(0.0, 0.5, 0.0))
    site.box_pos[1] = s.wall.surface_y_m + s.box.half_extents_m[1]      # just touching
    for k in range(6000):
        if k % 8 == 0:
            feed_force(site, 2, -force_n, k + 1)
        site.step()
    depth = s.wall.surface_y_m - (site.box_pos[1] - s.box.half_extents_m[1])
    assert site.wall_contact
    assert depth == pytest.approx(force_n / s.wall.stiffness_n_per_m, rel=1e-6)
    assert abs(site.box_vel[1]) < 1e-9


@pytest.mark.parametrize("approach_m_per_s", [0.05, 0.2])
def test_contact_onset_impulse_equals_hand_momentum(approach_m_per_s):
    s = isolated()
    me = dataclasses.replace(s.site(1), local_stiffness_n_per_m=0.0,
                             local_damping_n_s_per_m=0.0, max_force_n=1e6)
    s = s.replace(sites=(me, s.site(2)))
    site = SiteVE(s, 1, hip_pos=(0.0, -0.03, 0.0))
    T, h = s.control_period_s, s.box.half_extents_m[1]
    y = -h - 0.0005                                       # 0.5 mm below the -y face
    impulse = 0.0
    forces = []
    for _ in range(30):
        site.set_hip((0.0, y, 0.0), (0.0, approach_m_per_s, 0.0))
        site.step()
        forces.append(site.user_force[1])
        impulse += site.user_force[1] * T
        y += approach_m_per_s * T
    mh = s.site(1).hand_mass_kg
    # pushes the hand back (-y) with total impulse m_h v_c over N_c = 2 samples (eq 7.2)
    assert impulse == pytest.approx(-mh * approach_m_per_s, rel=1e-12)
    nonzero = [f for f in forces if f != 0.0]
    assert len(nonzero) == s.contact_impulse_samples
    assert nonzero[0] == pytest.approx(-mh * approach_m_per_s / (T * 2), rel=1e-12)


def test_rendered_force_is_clipped_to_the_device_maximum():
    s = isolated()
    me = dataclasses.replace(s.site(1), max_force_n=3.0)
    s = s.replace(sites=(me, s.site(2)))
    site = SiteVE(s, 1, hip_pos=(0.0, -0.015, 0.0))     # 5 mm deep: k·d ≈ 10 N
    site.set_hip((0.0, -0.015, 0.0), Z)
    site.step()
    assert math.hypot(*site.user_force) == pytest.approx(3.0, rel=1e-12)
    assert site.force_clipped and site.user_force[1] < 0


def _zoh_model(m: float, b: float, T: float) -> tuple[np.ndarray, np.ndarray]:
    M = np.zeros((3, 3)); M[0, 1] = 1.0; M[1, 1] = -b / m; M[1, 2] = 1.0 / m
    E = expm(M * T)
    return E[:2, :2], E[:2, 2]


@pytest.mark.parametrize("b", [0.0, 1.0, 10.0])
@pytest.mark.parametrize("n", [1, 5, 11])
def test_predictor_equals_brute_force_stepping_under_constant_force(b, n):
    m, Tt, f = 0.4, 0.008, 1.7
    Ad, Bd = _zoh_model(m, b, Tt)
    state = np.array([0.012, -0.3])
    for _ in range(n):
        state = Ad @ state + Bd * f
    x, v = predict_axis(0.012, -0.3, f, mass_kg=m, damping_n_s_per_m=b, horizon_s=n * Tt)
    assert x == pytest.approx(state[0], abs=1e-13)
    assert v == pytest.approx(state[1], abs=1e-13)


def test_predictor_is_continuous_in_the_damping_limit():
    a = predict_axis(0.0, 0.1, 1.0, mass_kg=0.4, damping_n_s_per_m=0.0, horizon_s=0.088)
    b = predict_axis(0.0, 0.1, 1.0, mass_kg=0.4, damping_n_s_per_m=1e-9, horizon_s=0.088)
    assert a == pytest.approx(b, rel=1e-9)


def test_zoh_of_a_free_mass_conserves_work_and_energy():
    """Under a constant force the ZOH step is exact: ΔKE equals the work F·Δx."""
    m, T, F = 0.4, 1e-3, 2.5
    x, v = 0.0, 0.3
    for _ in range(1000):
        x2, v2 = zoh_step_1d(x, v, F, m, T)
        assert 0.5 * m * (v2 ** 2 - v ** 2) == pytest.approx(F * (x2 - x), rel=1e-9)
        x, v = x2, v2


def test_sampled_spring_gains_energy_at_the_closed_form_rate_and_damping_removes_it():
    """f = -k x sampled: det(A) = 1 + kT²/(2m) per step (undamped growth); with the
    wall's damping the discrete modes lie inside the unit circle."""
    m, T = 0.4, 1e-3
    for k, b, expect_growth in ((1000.0, 0.0, True), (1000.0, 10.0, False)):
        A = np.array([[1 - T * T * k / (2 * m), T - T * T * b / (2 * m)],
                      [-T * k / m, 1 - T * b / m]])
        x, v = 0.01, 0.0
        energies = []
        for _ in range(5000):
            f = -k * x - b * v
            x, v = zoh_step_1d(x, v, f, m, T)
            energies.append(0.5 * m * v * v + 0.5 * k * x * x)
        rho = max(abs(np.linalg.eigvals(A)))
        if expect_growth:
            assert np.linalg.det(A) == pytest.approx(1 + k * T * T / (2 * m), rel=1e-12)
            assert rho > 1.0
            # energy after N steps grows like rho^(2N), within the oscillation of the
            # quadratic form: compare cycle-averaged energies
            e0, e1 = np.mean(energies[:400]), np.mean(energies[-400:])
            assert e1 / e0 == pytest.approx(rho ** (2 * 4600), rel=0.05)
        else:
            assert rho < 1.0
            assert energies[-1] < 1e-6 * energies[0]
