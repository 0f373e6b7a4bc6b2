"""Two real site processes: each keeps its own 1 kHz loop while the other runs, a site
stops cleanly on SIGTERM (its loop process with it), and with a peer link a live change
made at one site is applied at the other."""

from __future__ import annotations

import os
import signal
import time

import pytest

from cohaptic.engine import load_session, parse_session
from site_helpers import (free_port, loop_clock, pid_alive, site_process, start_site,
                                wait_until)

SESSION = "two-user-prediction"


def _tick_rate(sites, seconds: float = 2.0) -> list[float]:
    a = [loop_clock(s) for s in sites]
    time.sleep(seconds)
    b = [loop_clock(s) for s in sites]
    return [(kb - ka) / (tb - ta) for (ka, ta), (kb, tb) in zip(a, b)]


def test_two_sites_without_peers_each_run_at_1khz_and_stop_cleanly(tmp_path):
    s1 = start_site(tmp_path, session=SESSION, site=1, device="sim")
    s2 = start_site(tmp_path, session=SESSION, site=2, device="sim")
    try:
        assert s1.get("/api/health") == {"status": "ok", "site": 1}
        assert s2.get("/api/health") == {"status": "ok", "site": 2}
        assert s1.get("/api/session")["fingerprint"] == s2.get("/api/session")["fingerprint"]
        rates = _tick_rate([s1, s2])
        assert all(r >= 990.0 for r in rates), rates
        # the simulated users move their hands (the scenarios play)
        h = s1.get("/api/state")["device"]
        assert h["kind"] == "sim" and h["sim_scenario"] >= 0
        loop_pid = s1.get("/api/metrics")["loop"]["loop_pid"]
        assert pid_alive(loop_pid)
    finally:
        code1 = s1.stop(sig=signal.SIGTERM)
        code2 = s2.stop(sig=signal.SIGINT)
    assert code1 == 0 and code2 == 0, (s1.log(), s2.log())
    deadline = time.monotonic() + 15
    while pid_alive(loop_pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not pid_alive(loop_pid), "the loop process outlived its site"
    # the resource tracker (same process group) reports double unregistrations and leaked
    # shared memory when it exits: wait for the group to be empty, then read the logs
    for sp in (s1, s2):
        while _group_alive(sp.proc.pid) and time.monotonic() < deadline + 15:
            time.sleep(0.05)
        assert "resource_tracker" not in sp.log() and "KeyError" not in sp.log(), sp.log()


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:          # pragma: no cover - a foreign process reused the id
        return True
    return True


@pytest.fixture(scope="module")
def linked(tmp_path_factory):
    # The links are emulated at the session's delay (88 ms each way): over bare loopback
    # the predictor would look 88 ms ahead over a ~0 ms link until the horizon has walked
    # down, a mistuned coupling that the engine's sync guard rightly cuts now and then.
    tmp = tmp_path_factory.mktemp("linked")
    p2 = free_port()
    emulate = ("--emulate-links",)
    with site_process(tmp, session=SESSION, site=2, device="sim", api_port=p2,
                      extra_args=emulate) as s2:
        with site_process(tmp, session=SESSION, site=1, device="sim",
                          peers={2: f"ws://127.0.0.1:{p2}"}, extra_args=emulate) as s1:
            deadline = time.monotonic() + 15
            while True:
                peers = s1.get("/api/peers")
                if peers and peers[0]["connected"]:
                    break
                assert time.monotonic() < deadline, f"link never came up: {peers}\n{s1.log()}"
                time.sleep(0.1)
            yield s1, s2


def test_peer_copies_fade_in_once_the_link_is_up(linked):
    s1, s2 = linked
    wait_until(lambda: [s.get("/api/state")["peers"][0]["weight"] for s in (s1, s2)] == [1.0, 1.0],
               10, "the peer copies never faded in")
    m = s1.get("/api/metrics")
    assert m["sync"]["peer_packets"] > 0 and set(m["sync"]["copy_discrepancy_m"]) == {"2"}


def test_a_gain_change_at_one_site_is_applied_at_the_other(linked):
    s1, s2 = linked
    # both sites check the change (the proposer, then the voter): let their analysis
    # imports finish first (tens of seconds at load 30), within the client's 30 s wait
    wait_until(lambda: all("analysis ready" in s.log() for s in (s1, s2)), 200,
               "the analysis imports", poll_s=0.2)
    r = s1.put("/api/session/gains", {"site": 2, "peer": 1, "copy_stiffness_n_per_m": 40.0})
    assert r.status_code == 200, r.text
    fp = r.json()["fingerprint"]
    wait_until(lambda: s2.get("/api/session")["fingerprint"] == fp, 10,
               "site 2 never applied site 1's change")
    live = parse_session(s2.get("/api/session")["session"])
    assert live.gains(2, 1).copy_stiffness_n_per_m == 40.0
    assert live.gains(1, 2) == load_session(SESSION).gains(1, 2)
    r = s2.put("/api/session/scheme", {"scheme": "ff-predictive"})
    assert r.status_code == 200, r.text
    wait_until(lambda: s1.get("/api/state")["scheme"] == "ff-predictive", 10,
               "site 1's loop never switched scheme")
