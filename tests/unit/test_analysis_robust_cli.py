"""``cohaptic analyze`` margins and ``cohaptic optimize``'s robust options: JSON shape,
bad input as one line naming the value (exit 2), nothing written."""

from __future__ import annotations

import json

import pytest
from cohaptic.cli import main


def test_analyze_json_has_the_margins_and_the_hand_set(capsys):
    assert main(["analyze", "--session", "two-user-ff-prediction", "--users", "arm-range",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    m = out["delay_margin"]
    assert (m["thesis"]["min_rtt_ms"], m["thesis"]["max_rtt_ms"]) == (16.0, 256.0)
    assert m["all_users"]["max_rtt_ms"] <= m["thesis"]["max_rtt_ms"]
    assert out["hands"]["points"] == 8
    assert out["hands"]["forcing_user"]["radius"] > 0.9


def test_analyze_table_prints_the_margins(capsys):
    assert main(["analyze", "--session", "two-user-prediction"]) == 0
    assert "stable round trips (design 176 ms): ≤16-184 ms" in capsys.readouterr().out


@pytest.mark.parametrize("extra, named", [
    (["--delay-margin-ms", "170"], "--delay-margin-ms 170"),
    (["--delay-margin-ms", "-8"], "--delay-margin-ms"),
    (["--jitter-ms", "-1"], "--jitter-ms"),
    (["--users", "no-such-file.toml"], "no-such-file.toml"),
    (["--free", "kff"], "--free kff"),
    (["--free", "k12"], "'k12'"),
    (["--method", "weighted", "--weights", "1,2"], "--weights"),
    (["--robust-delta", "1.5", "--delay-margin-ms"], "--robust-delta"),
])
def test_bad_robust_options_are_one_line_exit_2_nothing_written(extra, named, tmp_path, capsys):
    out = tmp_path / "o.toml"
    assert main(["optimize", "--session", "two-user-prediction", *extra, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert named in err and len(err.splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize("body, named", [
    ("mass_kg = [1.0, 0.1]\ndamping_n_s_per_m = [0, 10]\nstiffness_n_per_m = [0, 300]\n",
     "mass_kg range is inverted"),
    ("mass_kg = []\ndamping_n_s_per_m = [0, 10]\nstiffness_n_per_m = [0, 300]\n", "mass_kg"),
])
def test_bad_hand_files_are_one_line(body, named, tmp_path, capsys):
    hands = tmp_path / "hands.toml"
    hands.write_text("[hands]\n" + body)
    out = tmp_path / "o.toml"
    assert main(["optimize", "--session", "two-user-prediction", "--users", str(hands),
                 "--out", str(out)]) == 2
    assert named in capsys.readouterr().err and not out.exists()


def test_a_hand_no_gains_can_hold_is_refused_naming_it(tmp_path, capsys):
    """A 10 g hand on a 1e5 N/m undamped arm grows by itself at 1 kHz (ρ ≫ 1)."""
    hands = tmp_path / "stiff.toml"
    hands.write_text("[hands]\nmass_kg = 0.01\ndamping_n_s_per_m = 0\nstiffness_n_per_m = 100000\n")
    out = tmp_path / "o.toml"
    assert main(["optimize", "--session", "two-user-prediction", "--users", str(hands),
                 "--maxiter", "2", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "100000 N/m" in err and "nothing written" in err and not out.exists()
