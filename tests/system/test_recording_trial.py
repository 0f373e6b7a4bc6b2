"""One recording across the session: a trial started at one site records at every site
from one agreed tick, stopped likewise; each file has its sidecar (trial, anchors,
measured clock offsets) and ``cohaptic report`` aligns them into every site's traces."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from cohaptic.analysis.report import align, find_recordings, load_recording
from cohaptic.engine.scenarios import SCENARIOS
from site_helpers import REPO, free_port, start_site, wait_healthy, wait_until

pytestmark = pytest.mark.timeout(240)
SESSION = "two-user-no-prediction"
PUSH = SCENARIOS.index("push-together")


def test_a_trial_started_at_one_site_is_recorded_at_every_site_and_reported_together(tmp_path):
    p1, p2 = free_port(), free_port()
    extra = ["--emulate-links", "--transport", "ws"]
    sites = [start_site(tmp_path, session=SESSION, site=2, device="sim", api_port=p2,
                        extra_args=extra, wait=False),
             start_site(tmp_path, session=SESSION, site=1, device="sim", api_port=p1,
                        peers={2: f"ws://127.0.0.1:{p2}"}, extra_args=extra, wait=False)]
    try:
        for s in sites:
            wait_healthy(s)
        wait_until(lambda: all(s.get("/api/peers")[0]["rtt_median_ms"] for s in sites), 60.0,
                   "the sites did not link")
        # the simulated users act out the scenarios on a wall-clock cycle: record a push
        def pushing() -> bool:
            st = sites[1].get("/api/state")
            return st["device"]["sim_scenario"] == PUSH and st["contact"]
        wait_until(pushing, 90.0, "the simulated users never pushed together", poll_s=0.2)
        r = sites[1].post("/api/recording/start", {"trial": "t-1"})
        assert r.status_code == 200, r.text
        assert sites[1].post("/api/recording/start", {"trial": "t-2"}).status_code == 409
        wait_until(lambda: all(s.get("/api/recording")["trial"] == "t-1" for s in sites), 30.0,
                   "a site did not start the trial")
        time.sleep(3.0)                       # what is recorded: three seconds of the trial
        r = sites[0].post("/api/recording/stop")          # stopped from the other site
        assert r.status_code == 200, r.text
        wait_until(lambda: all((s.get("/api/recording")["last"] or {}).get("trial") == "t-1"
                               for s in sites), 30.0, "a site did not stop the trial")
    finally:
        for s in sites:
            s.stop()
    folder = tmp_path / "out" / "recordings"
    files = find_recordings([folder])
    assert sorted(p.name for p in files) == ["t-1-site1.csv", "t-1-site2.csv"]
    metas = [json.loads(p.with_suffix(".json").read_text()) for p in files]
    assert {m["trial"] for m in metas} == {"t-1"} and len({m["start_tick"] for m in metas}) == 1
    assert all(m["rows"] > 1000 and set(m["clock_offsets_s"]) for m in metas), metas
    # one host, one monotonic clock: the true offset is 0, and NTP's estimate is off by at
    # most half the round trip (88 ms on this 176 ms link)
    assert all(abs(v) < 0.1 for m in metas for v in m["clock_offsets_s"].values()), metas

    al = align([load_recording(p) for p in files])
    assert sorted(al.box_m) == [1, 2] and al.t_s[-1] > 2.0
    for s in (1, 2):
        assert np.ptp(al.box_m[s][:, 1]) > 1e-3, "the box did not move in the recording"
        assert np.ptp(al.force_n[s][:, 1]) > 0.05, "no user force in the recording"
    out = tmp_path / "report"
    run = subprocess.run([sys.executable, "-m", "cohaptic.cli", "report", str(folder),
                          "--out", str(out)], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert run.returncode == 0, run.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sites"] == [1, 2] and summary["trial"] == "t-1"
    assert 0.0 < summary["rms_discrepancy_m"] < 0.02
    assert {p.name for p in out.iterdir()} >= {"positions.png", "forces.png", "discrepancy.png",
                                               "summary.csv", "summary.json"}
