"""The thesis's published measures, reproduced from its published gains (Tables 6.3, 8.3).

Reading choices (eq 5.2, Ch 4.2, docs/reproduction.md): uniform average over Ω ∈ (0, 10]
rad/s, forcing user only coupled for h and g, no user for d, predictor damping = bw of
the environment, feedforward of the local interaction force.
"""

from __future__ import annotations

import pytest

from cohaptic.analysis import evaluate, is_stable, spectral_radii
from cohaptic.engine import load_session

TABLE_6_3 = {  # free f1 f2 f3 | contact f1 f2 f3
    "two-user-no-prediction": (0.60, 0.38, 0.87, 0.41, 0.87, 0.96),
    "two-user-prediction": (0.59, 0.20, 0.21, 0.43, 0.77, 0.90),
    "two-user-ff-prediction": (0.41, 0.20, 0.37, 0.46, 0.57, 0.91),
}
TABLE_8_3 = (0.49, 0.06, 0.13, 0.45, 0.43, 0.86)


def _row(ev):
    return tuple(ev[env][f] for env in ("free", "contact") for f in ("f1", "f2", "f3"))


@pytest.mark.parametrize("preset", sorted(TABLE_6_3))
def test_table_6_3_within_0_05(preset):
    got = _row(evaluate(load_session(preset)))
    for g, want in zip(got, TABLE_6_3[preset]):
        assert g == pytest.approx(want, abs=0.05)


def test_table_8_3_within_0_03_with_user_3_forcing():
    got = _row(evaluate(load_session("three-user"), forcing_site=3))
    for g, want in zip(got, TABLE_8_3):
        assert g == pytest.approx(want, abs=0.03)


@pytest.mark.parametrize("preset", [*sorted(TABLE_6_3), "three-user"])
def test_published_designs_meet_the_thesis_stability_constraint(preset):
    ok, worst = is_stable(load_session(preset), 0.99)
    assert ok and 0.9 < worst < 0.99


def test_no_prediction_design_is_just_unstable_with_both_pure_mass_users_coupled():
    r = spectral_radii(load_session("two-user-no-prediction"))
    assert 1.0 < r["free"]["all_users"] < 1.01       # pure-mass hands, both coupled: ρ ≈ 1.002
    assert r["contact"]["all_users"] < 1.0


def test_prediction_gains_need_prediction_beyond_eleven_packets():
    """Thesis 7.2.1: the Prediction gains go unstable without prediction (marginal at
    n = 11 in the linear model, clear from n = 12)."""
    no_pred = load_session("two-user-prediction").with_scheme("distributed")
    assert 0.999 < spectral_radii(no_pred)["free"]["all_users"] < 1.0
    assert spectral_radii(no_pred.with_rtt(0.192))["free"]["all_users"] > 1.0


def test_band_weighting_is_a_weighted_mean_over_the_grid():
    """l(Ω) = 1 for Ω ≤ 1 rad/s, else 0, on the default grid (Ω_k = k/20) equals the plain
    mean over the 20-point band (0, 1]: the same frequencies, the same average."""
    from cohaptic.analysis import Band, responses, transparency

    s = load_session("two-user-prediction")
    weighted = Band(weight=lambda om: (om <= 1.0 + 1e-12).astype(float))
    narrow = Band(hi_rad_s=1.0, points=20)
    a = transparency(responses(s, "free", band=weighted), weighted)
    b = transparency(responses(s, "free", band=narrow), narrow)
    assert a == pytest.approx(b, rel=1e-12)
    assert a["f2"] != pytest.approx(transparency(responses(s, "free"))["f2"], rel=1e-3)
