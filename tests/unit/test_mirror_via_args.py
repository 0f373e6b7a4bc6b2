"""``cohaptic site --via``: each inconsistent or malformed flag is one line naming it, and a
well-formed one names the mirror of that peer's link."""

from __future__ import annotations

import argparse

import pytest

from cohaptic.commands.mirror_via import parse_vias
from cohaptic.engine import load_session
from cohaptic.engine.errors import CohapticError

SESSION = load_session("two-user-prediction")


def _args(tmp_path, via, token=True):
    f = tmp_path / "mirror-token"
    f.write_text("mirror-token-0123456789\n")
    return argparse.Namespace(via=via, mirror_token_file=str(f) if token else None)


def test_a_well_formed_via_names_the_mirror_of_that_link(tmp_path):
    vias = parse_vias(_args(tmp_path, ["2=udp://127.0.0.1:9100"]), SESSION, 1, "udp")
    assert set(vias) == {2}
    assert (vias[2].host, vias[2].port) == ("127.0.0.1", 9100)


@pytest.mark.parametrize("via,token,transport,says", [
    (["2=udp://127.0.0.1:9100"], True, "ws", "--via needs datagrams"),
    (["2=udp://127.0.0.1:9100"], False, "udp", "--mirror-token-file"),
    (["2=ws://127.0.0.1:9100"], True, "udp", "--via"),
    (["2=udp://127.0.0.1:99999"], True, "udp", "--via"),
    (["2=udp://127.0.0.1"], True, "udp", "--via"),
    (["9=udp://127.0.0.1:9100"], True, "udp", "--via"),
    (["1=udp://127.0.0.1:9100"], True, "udp", "--via"),
    (["udp://127.0.0.1:9100"], True, "udp", "--via"),
])
def test_a_bad_via_is_one_line_naming_it(tmp_path, via, token, transport, says):
    with pytest.raises(CohapticError) as err:
        parse_vias(_args(tmp_path, via, token), SESSION, 1, transport)
    assert says in str(err.value) and "\n" not in str(err.value)


def test_a_mirror_token_without_via_is_refused(tmp_path):
    with pytest.raises(CohapticError, match="needs --via"):
        parse_vias(_args(tmp_path, []), SESSION, 1, "udp")
