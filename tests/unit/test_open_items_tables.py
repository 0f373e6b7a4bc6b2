"""The open items' tables: the sessions they compare are the topologies they name, and
the four-user designs meet the design constraints they are stated to meet."""

from __future__ import annotations

import pytest

from cohaptic.analysis import evaluate
from cohaptic.analysis.comparisons import main, table, with_topology
from cohaptic.engine import load_session


@pytest.mark.parametrize("topology, relay, pairs", [
    ("star", False, {(1, 3), (2, 3)}),
    ("star", True, {(1, 3), (2, 3)}),
    ("line", False, {(1, 2), (2, 3)}),
    ("ring", False, {(1, 2), (1, 3), (2, 3)}),
])
def test_with_topology_keeps_the_topologys_links_and_their_gains(topology, relay, pairs):
    full = load_session("three-user")
    s = with_topology(full, topology, hub=3, relay=relay)
    assert {tuple(sorted((ln.a, ln.b))) for ln in s.links} == pairs
    assert s.relay_via == (3 if relay else None)
    for ln in s.links:
        assert ln == full.link(ln.a, ln.b)


def test_table_prints_the_command_columns():
    out = table([{"a": 1, "b": 0.12345, "c": True}], [("a", "A"), ("b", "B"), ("c", "C")])
    assert out.splitlines() == ["| A | B | C |", "|---|---|---|", "| 1 | 0.123 | yes |"]


def test_an_unknown_table_is_exit_2(capsys):
    with pytest.raises(SystemExit) as info:
        main(["triangles"])
    assert info.value.code == 2


@pytest.mark.parametrize("session, peers", [("four-user", 3), ("four-user-star", None)])
def test_the_demo_serves_the_four_user_sessions(tmp_path, session, peers):
    from cohaptic.commands.demo import site_commands

    cmds = site_commands(tmp_path / "token", 9001, None, session=session)
    s = load_session(session)
    assert [c.site_id for c in cmds] == list(s.site_ids)
    for c in cmds:
        n = sum(a == "--peer" for a in c.argv)
        assert n == (peers if peers is not None else len(s.peers(c.site_id)))
        assert c.argv[c.argv.index("--session") + 1] == session


@pytest.mark.parametrize("preset", ["four-user", "four-user-star"])
def test_the_four_user_designs_meet_the_thesis_constraints(preset):
    """Ch 6 B's constraints, as the optimiser states them (active ones met to 1e-6)."""
    ev = evaluate(load_session(preset))
    assert ev["free"]["f1"] < 0.6 + 1e-6
    assert ev["contact"]["f1"] < 0.5 + 1e-6
    for env in ("free", "contact"):
        for config in ("forcing_user", "no_user"):
            assert ev[env]["spectral_radius"][config] < 0.99 + 1e-6
        assert ev[env]["spectral_radius"]["all_users"] < 1.0     # stable with every user holding
