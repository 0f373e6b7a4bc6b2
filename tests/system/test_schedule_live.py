"""Two running sites following a gain schedule: the measured round trip picks the row,
the change is agreed and applied at both sites (one fingerprint), a new emulated delay
moves both to the next row, and ``/api/session`` says which row and why. A schedule for
another session is refused before the site starts."""

from __future__ import annotations

import subprocess
import sys

import pytest

from cohaptic.analysis.schedule import apply_gains, build_schedule, candidate_of, grid_rtts_s
from cohaptic.analysis.schedule_table import schedule_to_toml
from cohaptic.engine import load_session
from site_helpers import free_port, site_process, wait_until

SESSION = "two-user-prediction"        # emulated at its own 176 ms round trip
DESIGNS = (SESSION, "two-user-ff-prediction", "two-user-no-prediction")


@pytest.fixture(scope="module")
def schedule_file(tmp_path_factory):
    base = load_session(SESSION)
    sch = build_schedule(base, [candidate_of(load_session(n)) for n in DESIGNS],
                         grid_rtts_s(base, 0, 480, 32))
    path = tmp_path_factory.mktemp("schedule") / "schedule.toml"
    path.write_text(schedule_to_toml(sch))
    return path, sch


def _row_at(sch, rtt_s: float) -> int:
    return sch.row_index(rtt_s)


def _design_fingerprint(sch, k: int) -> str:
    d = sch.rows[k].design
    return apply_gains(load_session(SESSION), d.scheme, d.gains).fingerprint()


def test_both_sites_move_to_the_row_of_the_measured_round_trip(tmp_path, schedule_file):
    path, sch = schedule_file
    # a short emulated path (bristol, 14 ms) puts both sites in row 1, the session's own
    # design; 300 ms is row 3 or 4 (a load-inflated measurement: the same design)
    target = _row_at(sch, 0.300)
    assert sch.rows[target].design.label == "two-user-no-prediction"
    expected = _design_fingerprint(sch, target)
    p2 = free_port()
    args = ("--emulate-links", "--link-profile", "bristol", "--schedule", str(path))
    with site_process(tmp_path, session=SESSION, site=2, device="sim", api_port=p2,
                      extra_args=args) as s2:
        with site_process(tmp_path, session=SESSION, site=1, device="sim",
                          peers={2: f"ws://127.0.0.1:{p2}"}, extra_args=args) as s1:
            sites = (s1, s2)
            wait_until(lambda: all(s.get("/api/peers")[0]["connected"] for s in sites), 30,
                       f"the link never came up:\n{s1.log()}")
            wait_until(lambda: s1.get("/api/session")["schedule"]["measured_rtt_ms"] is not None,
                       30, "the follower never measured the round trip")
            # every change is checked by the stability worker at both sites: it imports
            # the analysis in a process of its own first (seconds; minutes under load)
            wait_until(lambda: all("analysis ready" in s.log() for s in sites), 200,
                       "the analysis worker never became ready", poll_s=0.5)
            for site, peer in ((s1, 2), (s2, 1)):
                assert site.put(f"/api/links/{peer}/emulation", {"rtt_s": 0.30}).status_code == 200

            def moved() -> bool:
                docs = [s.get("/api/session") for s in sites]
                return all(d["fingerprint"] == expected for d in docs)

            wait_until(moved, 90,
                       f"the 300 ms row was never applied at both sites: "
                       f"{[s.get('/api/session').get('schedule') for s in sites]}\n{s1.log()}",
                       poll_s=0.25)
            for s in sites:
                st = s.get("/api/session")["schedule"]
                assert st["row"] == target + 1 or sch.rows[st["row"] - 1].design.same_design(
                    sch.rows[target].design), st
                assert s.get("/api/state")["scheme"] == "distributed"
            # the proposer counts its switch once the agreed change has returned to it
            wait_until(lambda: s1.get("/api/session")["schedule"]["switches"] >= 1, 30,
                       "the proposer never counted its switch")
            st = s1.get("/api/session")["schedule"]
            assert st["proposer"] and st["measured_rtt_ms"] > 224, st
            assert "round trip" in st["why"] and "row" in st["why"], st
            assert not s2.get("/api/session")["schedule"]["proposer"]


def _site_cli(tmp_path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cohaptic.cli", "site", "--site", "1",
                           "--device", "sim", "--no-viewer", "--api-port", str(free_port()), *args],
                          cwd=tmp_path, capture_output=True, text=True, timeout=60)


def test_a_schedule_for_another_session_is_refused_with_the_reason(tmp_path, schedule_file):
    path, _ = schedule_file
    out = _site_cli(tmp_path, "--session", "three-user", "--schedule", str(path))
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1, out.stderr
    assert "does not fit session 'three-user'" in lines[0]
    out = _site_cli(tmp_path, "--session", SESSION, "--schedule", str(tmp_path / "none.toml"))
    assert out.returncode == 2 and "no schedule file" in out.stderr, out.stderr
