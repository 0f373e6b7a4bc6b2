"""Goal programming (Ch 6, 8.2): constraints met, objective no worse than the thesis's."""

from __future__ import annotations

import numpy as np
import pytest

from cohaptic.analysis import evaluate
from cohaptic.analysis.optimize import (
    Goals,
    new_site_design,
    objective_of,
    optimize_gains,
    symmetric_design,
)
from cohaptic.engine import CohapticError, load_session, session_to_toml


def _meets(ev, goals: Goals) -> bool:
    tol = 1e-6
    ok = ev["free"]["f1"] <= goals.f1_free + tol and ev["contact"]["f1"] <= goals.f1_contact + tol
    for env in ("free", "contact"):
        rho = ev[env]["spectral_radius"]
        ok &= all(rho[c] <= goals.delta + tol for c in goals.configurations)
        ok &= rho["all_users"] <= goals.all_users_limit + tol
    return bool(ok)


def test_slsqp_beats_table_6_2_ff_prediction_gains_and_meets_the_goals(tmp_path):
    start = load_session("two-user-ff-prediction")
    goals = Goals()
    r = optimize_gains(start, goals=goals)
    assert r.start_objective == pytest.approx(objective_of(evaluate(start)))
    assert r.feasible
    assert r.objective < r.start_objective - 0.1
    # the written session, loaded back, evaluates to the same numbers and meets the goals
    path = tmp_path / "best.toml"
    path.write_text(session_to_toml(r.session))
    again = load_session(path)
    ev = evaluate(again)
    assert _meets(ev, goals)
    assert objective_of(ev) == pytest.approx(r.objective, rel=1e-9)
    assert again.scheme == "ff-predictive"
    assert again.gains(1, 2) == again.gains(2, 1)   # symmetric design


def test_symmetric_design_round_trips_the_gain_vector():
    s = load_session("two-user-prediction")
    d = symmetric_design(s)
    y = np.array([1500.0, 20.0, 40.0, 2.0, 90.0, 5.0])
    t = d.apply(s, y)
    np.testing.assert_array_equal(d.read(t), y)
    assert t.site(2).local_stiffness_n_per_m == 1500.0
    assert t.gains(2, 1).user_damping_n_s_per_m == 5.0


def test_new_site_design_touches_only_the_new_site():
    s = load_session("three-user")
    d = new_site_design(s)
    assert d.names == ("k33", "b33", "ko13", "bo13", "k13", "b13", "ko23", "bo23", "k23", "b23")
    np.testing.assert_array_equal(d.read(s), [1916, 28, 48.6, 0.2, 60, 1.2, 53.1, 0.7, 35.5, 0.5])
    t = d.apply(s, np.arange(1.0, 11.0))
    assert t.site(1) == s.site(1) and t.site(2) == s.site(2)
    assert t.link(1, 2) == s.link(1, 2)
    assert t.gains(3, 2) == t.gains(2, 3)
    assert t.gains(1, 3).copy_stiffness_n_per_m == 3.0 and t.gains(2, 3).user_damping_n_s_per_m == 10.0


def test_three_user_search_keeps_sites_1_and_2_and_never_worsens_the_start():
    s = load_session("three-user")
    r = optimize_gains(s, maxiter=2)
    assert r.names[0] == "k33"
    assert r.session.link(1, 2) == s.link(1, 2) and r.session.site(1) == s.site(1)
    assert r.objective <= r.start_objective + 1e-12 or (r.feasible and not r.start_feasible)


def test_bad_bounds_and_methods_are_refused():
    s = load_session("two-user-prediction")
    with pytest.raises(CohapticError, match="unknown bound"):
        optimize_gains(s, bounds={"kx": (0, 1)})
    with pytest.raises(CohapticError, match="need 0 <= lo <= hi"):
        optimize_gains(s, bounds={"ko": (5, 1)})
    with pytest.raises(CohapticError, match="unknown method"):
        optimize_gains(s, method="annealing")
