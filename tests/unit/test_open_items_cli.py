"""The open items at the command line: the centralized scheme and mixed periods analysed,
schemes compared in one figure, and bad open-item input as one line with exit code 2."""

from __future__ import annotations

import json

import pytest

from cohaptic.cli import main
from cohaptic.engine import load_session
from cohaptic.engine.session import session_to_toml


def test_analyze_gives_the_centralized_scheme_f1_to_f3_and_radii(capsys):
    assert main(["analyze", "--session", "two-user-no-prediction", "--scheme", "centralized",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    # at the distributed design's gains the centralized loop is unstable (docs/open-items.md)
    assert out["free"]["spectral_radius"]["forcing_user"] > 1.0


def test_compare_overlays_the_schemes_in_one_figure_each(tmp_path, capsys):
    assert main(["analyze", "--compare", "distributed,ff-predictive", "--plots", str(tmp_path),
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"two-user-no-prediction (distributed)",
                        "two-user-ff-prediction (ff-predictive)"}
    for name in ("compare_h.png", "compare_g.png", "compare_d.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _write(tmp_path, doc) -> str:
    from cohaptic.engine.session import parse_session  # noqa: F401  (doc is a document)
    import tomli_w

    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps(doc))
    return str(path)


def _three() -> dict:
    return load_session("three-user").to_dict()


def _unreachable():
    doc = _three()
    doc["links"] = [ln for ln in doc["links"] if ln["sites"] == [1, 2]]
    return doc


def _relay_off_hub():
    doc = _three()
    doc["links"] = [ln for ln in doc["links"] if 1 in ln["sites"]]
    doc.update(topology="star", hub=1, relay_via=3)
    return doc


def _fractional_period():
    doc = _three()
    doc["links"][0]["packet_period_s"] = 0.0025
    return doc


@pytest.mark.parametrize("make, field", [
    (_unreachable, "links"), (_relay_off_hub, "relay_via"),
    (_fractional_period, "links[0].packet_period_s"),
])
def test_bad_open_item_input_is_one_line_and_exit_2(tmp_path, capsys, make, field):
    assert main(["analyze", "--session", _write(tmp_path, make())]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and field in err


def test_compare_needs_two_items(capsys):
    assert main(["analyze", "--compare", "distributed"]) == 2
    assert "--compare" in capsys.readouterr().err


def test_mixed_periods_are_analysed(tmp_path, capsys):
    s = load_session("three-user")
    doc = s.to_dict()
    doc["links"][0]["packet_period_s"] = 0.004
    assert main(["analyze", "--session", _write(tmp_path, doc), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["free"]["spectral_radius"]["forcing_user"] < 1.0
