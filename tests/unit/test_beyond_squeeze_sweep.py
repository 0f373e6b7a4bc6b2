"""The squeeze measure against the static force balance, the squeeze-aware objective in
the optimiser, and ``cohaptic sweep`` end to end on a short range."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from cohaptic.analysis.optimize import objective_of
from cohaptic.analysis.squeeze import K_REF_N_PER_M, squeeze_measure, squeeze_response
from cohaptic.engine import load_session


@pytest.mark.parametrize("preset", ["two-user-no-prediction", "two-user-prediction",
                                    "two-user-ff-prediction"])
def test_static_squeeze_matches_the_force_balance(preset):
    """±1 N on the two hands, at rest: copy u balances its user's 1 N, kff times the
    remote user's −1 N, the remote user's coupler toward a hand 1/k11 behind copy j, and
    the copy coupler: D = (1 − kff − kfb·k12/k11) / (kfb·k12 + ko)."""
    s = load_session(preset)
    g, me = s.gains(1, 2), s.site(1)
    kff = s.feedforward_gain if s.uses_feedforward else 0.0
    kfb, k12, ko = s.feedback_gain, g.user_stiffness_n_per_m, g.copy_stiffness_n_per_m
    closed = (1.0 - kff - kfb * k12 / me.local_stiffness_n_per_m) / (kfb * k12 + ko)
    got = squeeze_response(s, "free", 2, 1, np.array([1e-7]))[0]
    assert abs(got) == pytest.approx(closed, rel=1e-4)


def test_squeeze_measure_ranks_the_published_designs_as_the_simulator_does():
    """In push-together the simulator ranks prediction < no prediction < FF + prediction
    (2.34, 3.39, 3.58 mm); the thesis's f2 cannot (it has FF = prediction), the squeeze
    measure must."""
    m = {p: squeeze_measure(load_session(p)) for p in
         ("two-user-prediction", "two-user-no-prediction", "two-user-ff-prediction")}
    assert m["two-user-prediction"] < m["two-user-no-prediction"] < m["two-user-ff-prediction"]
    assert m["two-user-no-prediction"] == pytest.approx(10.2e-3 * K_REF_N_PER_M, rel=0.3)


def test_squeeze_aware_objective_adds_the_squeeze_terms():
    ev = {"free": {"f2": 0.1, "f3": 0.2}, "contact": {"f2": 0.3, "f3": 0.4}}
    assert objective_of(ev) == pytest.approx(1.0)
    assert objective_of({**ev, "squeeze": {"free": 0.5, "contact": 0.25}}) == pytest.approx(1.75)


def test_sweep_writes_csv_and_png_with_analysis_and_simulation(tmp_path, capsys):
    from cohaptic.cli import main
    from cohaptic.commands.sweep import COLUMNS, parse_range

    assert parse_range("0:100:50") == [0.0, 50.0, 100.0]
    assert main(["sweep", "--session", "two-user-prediction", "--rtt-ms", "0:50:50",
                 "--schemes", "predictive,distributed", "--duration-s", "1", "--engine", "reference",
                 "--out", str(tmp_path)]) == 0
    rows = list(csv.DictReader((tmp_path / "sweep.csv").open()))
    assert tuple(rows[0]) == COLUMNS
    assert [(r["scheme"], float(r["rtt_ms"])) for r in rows] == [
        ("predictive", 0.0), ("predictive", 48.0), ("distributed", 0.0), ("distributed", 48.0)]
    assert rows[0]["rho_free_forcing"] == ""                  # no model below one period
    assert 0.9 < float(rows[1]["rho_free_forcing"]) < 1.0
    assert all(float(r["sim_rms_discrepancy_m"]) > 0 for r in rows)
    assert (tmp_path / "sweep.png").stat().st_size > 10_000


def test_sweep_rejects_a_bad_range(capsys):
    from cohaptic.cli import main

    assert main(["sweep", "--session", "two-user-prediction", "--rtt-ms", "10:0:5"]) != 0
    assert "--rtt-ms '10:0:5': need 0 <= START <= STOP" in capsys.readouterr().err
