"""A session that live sites can't run as it says (a star whose hub relays hands) is refused
by ``cohaptic site``, ``demo`` and ``compose`` in one line, never run as a plain star."""

from __future__ import annotations

import pytest

from cohaptic.cli import main


@pytest.mark.parametrize("argv", [
    ["site", "--session", "four-user-star", "--site", "1", "--no-viewer"],
    ["demo", "--session", "four-user-star", "--headless"],
    ["compose", "--session", "four-user-star"],
])
def test_a_relaying_star_is_refused_in_one_line(argv, capfd):
    code = main(argv)
    err = capfd.readouterr().err.strip()
    assert code == 2 and "\n" not in err and "relay_via = 3" in err, err
