"""``cohaptic analyze`` and ``cohaptic optimize``: JSON shape, files, one-line errors."""

from __future__ import annotations

import json

import pytest

from cohaptic.cli import main
from cohaptic.engine import load_session

TABLE_6_2_PREDICTION = "2000,29.8,47.1,1.9,105.7,9.1"


def test_analyze_gain_vector_json_equals_the_preset(capsys):
    assert main(["analyze", "--scheme", "predictive", "--delay-samples", "11",
                 "--gains", TABLE_6_2_PREDICTION, "--json"]) == 0
    by_vector = json.loads(capsys.readouterr().out)
    assert main(["analyze", "--session", "two-user-prediction", "--json"]) == 0
    by_session = json.loads(capsys.readouterr().out)
    assert by_vector == by_session
    for env in ("free", "contact"):
        assert set(by_vector[env]) == {"f1", "f2", "f3", "spectral_radius"}
        assert set(by_vector[env]["spectral_radius"]) == {"all_users", "forcing_user", "no_user"}
    assert by_vector["free"]["f2"] == pytest.approx(0.20, abs=0.05)


def test_analyze_delay_changes_the_answer(capsys):
    main(["analyze", "--scheme", "distributed", "--delay-samples", "2",
          "--gains", "2259,30,12.6,1.3,81.9,3.1", "--json"])
    short = json.loads(capsys.readouterr().out)
    main(["analyze", "--session", "two-user-no-prediction", "--json"])
    long = json.loads(capsys.readouterr().out)
    assert short["free"]["f2"] < long["free"]["f2"]


def test_analyze_writes_plots(tmp_path, capsys):
    assert main(["analyze", "--session", "two-user-ff-prediction", "--plots", str(tmp_path)]) == 0
    for name in ("h.png", "g.png", "d.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "f1" in capsys.readouterr().out


@pytest.mark.parametrize("argv,needle", [
    (["--scheme", "wavy", "--delay-samples", "11", "--gains", TABLE_6_2_PREDICTION], "unknown scheme"),
    (["--scheme", "predictive", "--delay-samples", "11", "--gains", "1,2,3"], "needs 6 values"),
    (["--scheme", "predictive", "--delay-samples", "11", "--gains", "1,2,-3,4,5,6"], "ko must be"),
    (["--scheme", "predictive", "--delay-samples", "0", "--gains", TABLE_6_2_PREDICTION], ">= 1"),
    (["--session", "no-such-session"], "no preset or file"),
])
def test_analyze_bad_input_is_one_line_and_exit_2(argv, needle, capsys):
    assert main(["analyze", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err and err.startswith("cohaptic analyze: error:")


def test_optimize_writes_a_session_the_others_load(tmp_path, capsys):
    out = tmp_path / "mine.toml"
    rc = main(["optimize", "--session", "two-user-ff-prediction", "--rtt-ms", "144",
               "--out", str(out), "--json", "--no-progress", "--maxiter", "4"])
    summary = json.loads(capsys.readouterr().out)
    assert rc == 0 and summary["feasible"]
    s = load_session(out)
    assert s.one_way_delay_s(1, 2) == pytest.approx(0.072)
    assert s.site(1).local_stiffness_n_per_m == pytest.approx(summary["gains"]["k11"])
    assert summary["objective"] <= summary["start_objective"]


def test_optimize_refuses_a_delay_the_model_cannot_represent(tmp_path, capsys):
    assert main(["optimize", "--session", "two-user-ff-prediction", "--rtt-ms", "140",
                 "--out", str(tmp_path / "x.toml")]) == 2
    err = capsys.readouterr().err
    assert "not a whole number of packet periods" in err and "64 or 72 ms" in err
    assert not (tmp_path / "x.toml").exists()


def test_optimize_bad_bound_is_an_error(tmp_path, capsys):
    assert main(["optimize", "--session", "two-user-prediction", "--bound", "ko=9",
                 "--out", str(tmp_path / "x.toml")]) == 2
    assert "NAME=LO:HI" in capsys.readouterr().err
