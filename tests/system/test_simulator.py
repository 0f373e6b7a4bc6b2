"""The multi-site simulator and `cohaptic simulate`: the thesis's experiments, run.

Stability here is the simulator's verdict (finite, inside the workspace, relative energy
of the copies not growing), cross-checked where it matters against what the linear model
says about the same gains (docs/analysis.md).
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from cohaptic.engine import load_session
from cohaptic.engine.simulator import run_scenario
from cohaptic.engine.trace import read_csv

PRESETS_2 = ("two-user-no-prediction", "two-user-prediction", "two-user-ff-prediction")


@pytest.mark.parametrize("preset", PRESETS_2)
def test_push_together_at_176_ms_is_stable_for_every_table_6_2_preset(preset):
    r = run_scenario(load_session(preset), "push-together")
    assert r.metrics.stable, r.metrics.reason
    # the copies stay together to within millimetres while the box travels ±15 mm
    assert r.metrics.peak_discrepancy_m < 0.01
    assert not any(r.guard_trips.values())       # the safety guard never acts in nominal runs


def test_prediction_reduces_free_motion_discrepancy():
    """Table 6.3's f2/f3 free: prediction roughly halves the discrepancy (0.38 -> 0.20)."""
    d = {p: run_scenario(load_session(p), "push-together").metrics.rms_discrepancy_m for p in PRESETS_2}
    assert d["two-user-prediction"] < 0.8 * d["two-user-no-prediction"]


def test_feedforward_reduces_discrepancy_in_wall_contact():
    """Table 6.3's f2 contact: 0.87 (no prediction) > 0.77 (prediction) > 0.57 (FF)."""
    d = {p: run_scenario(load_session(p), "push-to-wall").metrics.rms_discrepancy_m for p in PRESETS_2}
    assert d["two-user-ff-prediction"] < d["two-user-prediction"] < d["two-user-no-prediction"]


@pytest.mark.parametrize("scenario", ["push-together", "push-to-wall"])
def test_three_users_are_stable_in_free_motion_and_in_contact(scenario):
    r = run_scenario(load_session("three-user"), scenario)
    assert r.metrics.stable, r.metrics.reason
    assert r.metrics.peak_discrepancy_m < 0.01


def test_hands_off_copies_converge():
    r = run_scenario(load_session("three-user"), "hands-off")
    assert r.metrics.stable
    assert r.metrics.peak_discrepancy_m > 1e-3              # the shove did separate them
    assert r.metrics.final_discrepancy_m < 1e-2 * r.metrics.peak_discrepancy_m


def test_jitter_and_burst_loss_keep_ff_predictive_stable():
    s = load_session("two-user-ff-prediction")
    clean = run_scenario(s, "push-together")
    rough = run_scenario(s.with_channel(jitter_s=0.010, loss=0.05, loss_model="gilbert"),
                         "push-together", seed=3)
    assert rough.metrics.stable, rough.metrics.reason
    drops = sum(c["dropped"] for c in rough.channel_stats.values())
    sent = sum(c["sent"] for c in rough.channel_stats.values())
    assert 0.03 < drops / sent < 0.07
    assert rough.metrics.rms_discrepancy_m < 3 * clean.metrics.rms_discrepancy_m


def test_same_seed_same_trace_and_other_seed_other_trace():
    s = load_session("two-user-prediction").with_channel(jitter_s=0.005, loss=0.02)
    a = run_scenario(s, "single-push", duration_s=2.0, seed=11).trace.table
    b = run_scenario(s, "single-push", duration_s=2.0, seed=11).trace.table
    c = run_scenario(s, "single-push", duration_s=2.0, seed=12).trace.table
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_centralized_baseline_renders_late_force_and_shows_the_hub_box():
    s = load_session("two-user-prediction").with_scheme("centralized")
    r = run_scenario(s, "push-together", duration_s=6.0)
    assert r.metrics.stable, r.metrics.reason
    hub, client = r.trace.positions("box", 1)[:, 1], r.trace.positions("box", 2)[:, 1]
    assert np.ptp(hub) > 0.01                                 # the users moved it
    # Row r is the state after tick r. The hub sends its box at ticks m = 8, 16, ...
    # (state before that tick's step = row m - 1); it arrives 88 ticks later and the
    # client shows exactly that, held, from row m + 88 on.
    m = np.arange(8, len(hub) - 96, 8)
    np.testing.assert_array_equal(client[m + 88], hub[m - 1])
    np.testing.assert_array_equal(client[m + 95], hub[m - 1])


def test_unstable_gains_end_cleanly_as_unstable():
    """Copy couplers far beyond the stability limit at 176 ms: reported unstable, and the
    guard keeps the boxes bounded."""
    import dataclasses

    s = load_session("two-user-no-prediction")
    ln = s.links[0]
    g = dataclasses.replace(ln.gains_at_a, copy_stiffness_n_per_m=3000.0, copy_damping_n_s_per_m=0.0)
    s = s.replace(links=(dataclasses.replace(ln, gains_at_a=g, gains_at_b=g),))
    r = run_scenario(s, "single-push", duration_s=6.0)
    assert not r.metrics.stable
    assert sum(r.guard_trips.values()) > 0
    assert max(np.abs(r.trace.positions("box", i)).max() for i in s.site_ids) < 1.0
    summary = json.dumps(r.summary(), allow_nan=False)        # finite: no NaN leaks out
    assert '"stable": false' in summary


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cohaptic.cli", *args], capture_output=True,
                          text=True, timeout=120)


def test_cli_json_and_outputs(tmp_path):
    p = run_cli("simulate", "--session", "two-user-ff-prediction", "--scenario", "single-push",
                "--duration-s", "2", "--rtt-ms", "80", "--out", str(tmp_path), "--json")
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    for key in ("scheme", "scenario", "sites", "rms_discrepancy_m", "peak_discrepancy_m",
                "rms_user_force_n", "stable", "sim_seconds", "wall_seconds"):
        assert key in doc
    assert doc["scheme"] == "ff-predictive" and doc["sites"] == [1, 2]
    assert doc["rtt_ms"] == {"1-2": 80.0}
    assert doc["sim_seconds"] == pytest.approx(2.0)
    cols, table = read_csv(tmp_path / "trace.csv")
    frame = pd.read_csv(tmp_path / "trace.csv")
    assert list(frame.columns) == cols and table.shape == (2000, len(cols))
    assert np.genfromtxt(tmp_path / "trace.csv", delimiter=",", names=True)["box1_y_m"].shape == (2000,)
    for png in ("positions.png", "forces.png"):
        assert (tmp_path / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("args, needle", [
    (("--session", "nope", "--scenario", "hands-off"), "session"),
    (("--session", "three-user", "--scenario", "hands-off", "--loss", "1.5"), "--loss"),
    (("--session", "three-user", "--scenario", "hands-off", "--rtt-ms", "-3"), "--rtt-ms"),
    (("--session", "three-user", "--scenario", "hands-off", "--duration-s", "0"), "--duration-s"),
])
def test_cli_bad_input_is_one_clear_line(args, needle):
    p = run_cli("simulate", *args)
    assert p.returncode != 0
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0]


def test_sync_guard_keeps_a_mistuned_mesh_bounded():
    """Predicting 88 ms ahead over a 1 ms link (a horizon far beyond the real delay) makes
    the three-user couplers drive the copies away together, exponentially: without the
    guard the boxes leave for tens of metres in half a second. The guard trips the links;
    each site carries on alone and every box stays within reach, forces within limits."""
    from cohaptic.engine.scenarios import make_behaviours
    from cohaptic.engine.simulator import Simulator

    s = load_session("three-user").with_rtt(0.002)
    sim = Simulator(s, make_behaviours("push-together", s))
    for site in sim.sites.values():
        for j in site.peer_ids:
            site.set_prediction_horizon(j, 0.088)
    trace = sim.run(6.0)
    assert not sim.aborted
    trips = [ln.guard_trips for site in sim.sites.values() for ln in site.links.values()]
    assert min(trips) >= 1
    for i in s.site_ids:
        assert np.isfinite(trace.positions("box", i)).all()
        assert np.abs(trace.positions("box", i)).max() < 1.0
        assert np.linalg.norm(trace.positions("force", i), axis=1).max() <= s.site(i).max_force_n + 1e-9
