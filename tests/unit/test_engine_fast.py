"""The fast engine against the reference engine: whole traces, tick by tick, to 1e-9.

Every scheme, scenario and interaction mode, both user models, impaired channels (jitter,
bursty loss, duplicates), the sync guard tripping, implausible packets refused,
re-synchronisation, the passivity backstop, the perceptual deadband, both force
predictors, eight sites; and what the fast kernel does not model (an option or a piece
of reference state it does not know) must come back from the reference engine, equal,
with a note. Runs are short (mostly 1.5-3 s simulated) so the reference side stays in seconds.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cohaptic.engine import load_session
from cohaptic.engine.fast import run_batch, run_scenario
from cohaptic.engine.fast.meshes import mesh_session
from cohaptic.engine.scenarios import face_contact, make_behaviours
from cohaptic.engine.session import SCHEMES, Session
from cohaptic.engine.simulator import Simulator
from cohaptic.engine.simulator import run_scenario as reference_run

SCENARIO_S = {"push-together": 2.0, "push-to-wall": 3.0, "single-push": 2.2, "hands-off": 1.5}
TOL = 1e-9


def reference(session: Session, scenario: str, duration_s: float, *, seed: int = 0,
              users: str = "impedance") -> Simulator:
    """The reference simulator, run as run_scenario runs it, kept for its internals."""
    sim = Simulator(session, make_behaviours(scenario, session), user_model=users, seed=seed,
                    grasp_offsets={i: face_contact(session, i).offset_m for i in session.site_ids})
    sim.run(duration_s)
    return sim


def assert_same(session: Session, scenario: str, duration_s: float, *, seed: int = 0,
                users: str = "impedance", expect_fast: bool = True) -> tuple:
    fast, note = run_scenario(session, scenario, duration_s=duration_s, seed=seed, user_model=users)
    ref = reference_run(session, scenario, duration_s=duration_s, seed=seed, user_model=users)
    if expect_fast:
        assert note == "", note
    a, b = fast.trace.table, ref.trace.table
    assert fast.trace.columns == ref.trace.columns
    assert a.shape == b.shape and a.shape[0] > 0
    bad = np.abs(a - b) > TOL
    if bad.any():
        row, col = np.argwhere(bad)[0]
        pytest.fail(f"first difference at row {row} ({ref.trace.columns[col]}): "
                    f"fast {a[row, col]!r}, reference {b[row, col]!r}")
    fs, rs = fast.summary(), ref.summary()
    for key in ("rms_discrepancy_m", "peak_discrepancy_m", "final_discrepancy_m", "rms_user_force_n"):
        assert fs[key] == pytest.approx(rs[key], abs=TOL), key
    for key in ("stable", "stability_reason", "sim_seconds", "channels", "guard_trips"):
        assert fs[key] == rs[key], key
    return fast, note


@pytest.mark.parametrize("interaction", ["push", "grasp"])
@pytest.mark.parametrize("scheme", SCHEMES)
@pytest.mark.parametrize("scenario", list(SCENARIO_S))
def test_three_sites_agree_tick_by_tick_for_every_scheme_scenario_and_interaction(
        scheme, scenario, interaction):
    session = load_session("three-user").with_scheme(scheme).replace(interaction=interaction)
    assert_same(session, scenario, SCENARIO_S[scenario])


@pytest.mark.parametrize("preset", ["two-user-no-prediction", "two-user-prediction",
                                    "two-user-ff-prediction"])
@pytest.mark.parametrize("scenario", ["push-together", "push-to-wall"])
def test_two_user_presets_agree(preset, scenario):
    assert_same(load_session(preset), scenario, SCENARIO_S[scenario])


def test_linear_users_agree():
    assert_same(load_session("three-user"), "push-together", 2.0, users="linear")


@pytest.mark.parametrize("seed", [1, 7])
def test_jitter_bursty_loss_and_duplicates_agree_seed_by_seed(seed):
    session = load_session("three-user").with_channel(
        jitter_s=0.012, loss=0.08, loss_model="gilbert", mean_burst_packets=4.0, duplicate=0.05)
    fast, _ = assert_same(session, "push-together", 2.5, seed=seed)
    ch = fast.channel_stats
    assert sum(c["dropped"] for c in ch.values()) > 0
    assert sum(c["duplicated"] for c in ch.values()) > 0


def test_bernoulli_loss_and_jitter_reorder_packets_and_agree():
    session = load_session("two-user-ff-prediction").with_channel(jitter_s=0.02, loss=0.1)
    assert_same(session, "push-to-wall", 3.0, seed=3)


def test_sync_guard_trips_and_refused_packets_agree():
    # Grasp under centralized: the hub couples delayed hands bilaterally; the couplers
    # diverge, the guard trips and the copies' packets leave the plausible ranges.
    session = load_session("three-user").with_scheme("centralized").replace(interaction="grasp")
    sim = reference(session, "push-together", 3.0)
    assert sum(ln.guard_trips for s in sim.sites.values() for ln in s.links.values()) > 0
    assert sum(s.range_rejections for s in sim.sites.values()) > 0
    fast, _ = assert_same(session, "push-together", 3.0)
    assert sum(fast.guard_trips.values()) > 0


def test_a_receiver_that_resets_its_packet_order_agrees():
    # Long bursts and 0.3 s jitter: only older-numbered packets for longer than a silence,
    # so the receiver takes one anyway (peer.py's restarted-sender rule).
    session = load_session("two-user-ff-prediction").with_channel(
        jitter_s=0.3, loss=0.2, loss_model="gilbert", mean_burst_packets=40.0)
    sim = reference(session, "push-together", 3.0, seed=2)
    assert sum(ln.order_resets for s in sim.sites.values() for ln in s.links.values()) > 0
    assert_same(session, "push-together", 3.0, seed=2)


def _variant(name: str) -> Session:
    from cohaptic.engine.session import parse_session

    doc = load_session("three-user").to_dict()
    if name == "3-D (not planar)":
        doc["planar"] = False
    elif name == "force clipped at 0.5 N":
        doc["sites"] = [dict(x, max_force_n=0.5) for x in doc["sites"]]
    elif name == "no onset impulse":
        doc["contact_impulse_samples"] = 0
    elif name == "star around site 3":
        doc["topology"], doc["hub"] = "star", 3
        doc["links"] = [ln for ln in doc["links"] if 3 in ln["sites"]]
    elif name == "centralized, hub 2":
        doc["scheme"], doc["hub"] = "centralized", 2
    elif name == "asymmetric delays, 4 ms packets, per-site gains":
        doc["links"] = [dict(ln, reverse_delay_s=0.02, packet_period_s=0.004,
                             at_site={str(ln["sites"][1]): {"copy_stiffness_n_per_m": 80.0}})
                        for ln in doc["links"]]
    elif name == "kfb, kff, Tc 2 ms, box off centre":
        doc.update(feedback_gain=0.7, feedforward_gain=0.3, control_period_s=0.002)
        doc["links"] = [dict(ln, one_way_delay_s=0.04) for ln in doc["links"]]
        doc["box"] = dict(doc["box"], initial_position_m=[0.05, 0.01, 0.0])
    return parse_session(doc)


@pytest.mark.parametrize("name", ["3-D (not planar)", "force clipped at 0.5 N", "no onset impulse",
                                  "star around site 3", "centralized, hub 2",
                                  "asymmetric delays, 4 ms packets, per-site gains",
                                  "kfb, kff, Tc 2 ms, box off centre"])
def test_session_variants_agree(name):
    assert_same(_variant(name), "push-to-wall", 3.0)


def test_eight_sites_agree():
    assert_same(mesh_session(8), "push-together", 1.5)


@pytest.mark.parametrize("case", ["pure-mass users push the box out", "delays doubled, lossy"])
def test_re_synchronisation_agrees(case):
    # The reference re-synchronises a copy (recovery.py) and stays silent meanwhile, so
    # the channels are given fewer packets and every later draw moves: the kernel must
    # follow both. Pure-mass users do not follow the plan and push the box out of the
    # workspace; at twice the design delays the copies split.
    if case.startswith("pure"):
        session, scenario, duration, users, seed = (load_session("two-user-no-prediction"),
                                                    "single-push", 6.0, "linear", 0)
    else:
        session = load_session("three-user").with_rtt(0.352).with_channel(
            jitter_s=0.01, loss=0.05, loss_model="gilbert")
        scenario, duration, users, seed = "push-together", 6.0, "impedance", 4
    sim = reference(session, scenario, duration, seed=seed, users=users)
    assert sum(s.recoveries for s in sim.sites.values()) > 0
    assert_same(session, scenario, duration, seed=seed, users=users)


@pytest.mark.parametrize("case", ["design delays, wall", "delays tripled, E0 = 10 mJ",
                                  "grasp, lossy channel"])
def test_passivity_backstop_agrees(case):
    # The TDPA observers and variable dampers (passivity.py), their energies in the
    # packets, the dampers in eq 5.5's model: tick by tick, and the energy they took out.
    if case.startswith("design"):
        session, scenario, duration = load_session("two-user-ff-prediction"), "push-to-wall", 4.0
        extra = {}
    elif case.startswith("delays"):
        session = load_session("three-user").with_rtt(0.528)
        scenario, duration, extra = "push-together", 4.0, {"initial_energy_j": 0.01}
    else:
        session = load_session("three-user").replace(interaction="grasp").with_channel(
            jitter_s=0.01, loss=0.1)
        scenario, duration, extra = "push-together", 3.0, {}
    on = session.replace(passivity=dataclasses.replace(session.passivity, enabled=True, **extra))
    fast, _ = assert_same(on, scenario, duration)
    ref = reference_run(on, scenario, duration_s=duration)
    assert ref.passivity_dissipated_j > 0.0
    assert fast.passivity_dissipated_j == pytest.approx(ref.passivity_dissipated_j, rel=1e-9)


@pytest.mark.parametrize("case", ["extrapolating receiver, wall", "holding receiver",
                                  "fixed fraction, lossy, with passivity"])
def test_perceptual_deadband_agrees(case):
    # The sender suppresses packets whose loss the receiver would not feel (deadband.py):
    # fewer transmits, so every later channel draw moves; the receiver reconstructs.
    session = load_session("three-user")
    scenario, duration = "push-together", 3.0
    if case.startswith("extrapolating"):
        session, scenario = load_session("two-user-ff-prediction"), "push-to-wall"
        changes = {"fraction": 0.1}
    elif case.startswith("holding"):
        changes = {"fraction": 0.2, "receiver": "hold"}
    else:
        session = session.with_channel(jitter_s=0.01, loss=0.05).replace(
            passivity=dataclasses.replace(session.passivity, enabled=True))
        changes = {"fraction": 0.15, "velocity_adaptive": False}
    on = session.replace(deadband=dataclasses.replace(session.deadband, **changes))
    fast, _ = assert_same(on, scenario, duration)
    due = sum(c["sent"] for c in reference_run(session, scenario, duration_s=duration)
              .channel_stats.values())
    assert sum(c["sent"] for c in fast.channel_stats.values()) < 0.8 * due


@pytest.mark.parametrize("case", ["wall", "doubled delays, lossy, deadband and passivity"])
def test_linear_force_predictor_agrees(case):
    # eq 5.5 with the net force extrapolated along its least-squares trend (force_predictor.py)
    session = load_session("two-user-ff-prediction")
    scenario, duration = "push-to-wall", 3.0
    if case.startswith("doubled"):
        session = load_session("three-user").with_rtt(0.352).with_channel(jitter_s=0.01, loss=0.05)
        session = session.replace(
            deadband=dataclasses.replace(session.deadband, fraction=0.1),
            passivity=dataclasses.replace(session.passivity, enabled=True))
        scenario = "push-together"
    linear = session.replace(force_predictor="linear")
    fast, _ = assert_same(linear, scenario, duration)
    held = reference_run(session, scenario, duration_s=duration)
    assert not np.array_equal(fast.trace.table, held.trace.table)   # the option acts


@pytest.mark.parametrize("predictor", ["linear", "coupled"])
def test_force_predictors_agree(predictor):
    # eq 5.5 with the net force extrapolated along its trend, or with every coupler
    # following the copy over the horizon (force_predictor.py)
    session = load_session("three-user").with_rtt(0.352).with_channel(jitter_s=0.01, loss=0.05)
    changed = session.replace(force_predictor=predictor)
    fast, _ = assert_same(changed, "push-together", 3.0)
    held = reference_run(session, "push-together", duration_s=3.0)
    assert not np.array_equal(fast.trace.table, held.trace.table)   # the option acts


def _forget_option(monkeypatch, name: str) -> None:
    """Make the fast engine's support table forget a session option it models, as it would
    not know one added tomorrow."""
    from cohaptic.engine.fast import support

    monkeypatch.setitem(support._KNOWN_FIELDS, "Session", support._KNOWN_FIELDS["Session"] - {name})


def test_an_option_the_kernel_lacks_falls_back_with_a_note(monkeypatch):
    _forget_option(monkeypatch, "passivity")
    session = load_session("two-user-ff-prediction")
    changed = session.replace(passivity=dataclasses.replace(session.passivity, enabled=True))
    fast, note = run_scenario(changed, "push-together", duration_s=1.0)
    assert "passivity" in note
    ref = reference_run(changed, "push-together", duration_s=1.0)
    np.testing.assert_array_equal(fast.trace.table, ref.trace.table)
    assert fast.passivity_dissipated_j == ref.passivity_dissipated_j
    # at its default the option does nothing, and the kernel runs the session
    _, note = run_scenario(session, "push-together", duration_s=0.2)
    assert note == ""


def test_new_state_in_the_reference_site_sends_runs_to_the_reference(monkeypatch):
    # Someone adds a feature to SiteVE that the kernel has not been taught: the fast
    # engine must notice it (not silently differ) and let the reference run.
    import cohaptic.engine.environment as site_module

    init = site_module.SiteVE.__init__

    def with_feature(self, *args, **kwargs):
        init(self, *args, **kwargs)
        self.new_filter_state = [0.0, 0.0, 0.0]

    monkeypatch.setattr(site_module.SiteVE, "__init__", with_feature)
    fast, note = run_scenario(load_session("three-user"), "hands-off", duration_s=0.5)
    assert "new_filter_state" in note
    ref = reference_run(load_session("three-user"), "hands-off", duration_s=0.5)
    np.testing.assert_array_equal(fast.trace.table, ref.trace.table)


def test_batch_run_r_is_the_single_run_with_seed_s_plus_r():
    session = load_session("three-user").with_channel(jitter_s=0.01, loss=0.05)
    runs, note = run_batch(session, "push-together", seeds=[5, 6, 7], duration_s=1.5)
    assert note == ""
    tables = [r.trace.table for r in runs]
    assert not np.array_equal(tables[0], tables[1])          # jitter and loss drawn per run
    ref = reference_run(session, "push-together", duration_s=1.5, seed=6)
    np.testing.assert_allclose(tables[1], ref.trace.table, rtol=0, atol=TOL)
    assert runs[1].channel_stats == ref.channel_stats


def test_unknown_engine_and_scenario_are_errors():
    session = load_session("three-user")
    with pytest.raises(ValueError, match="engine"):
        run_scenario(session, "push-together", engine="warp")
    with pytest.raises(ValueError, match="scenario"):
        run_scenario(session, "no-such-thing")


def _cli_json(capsys, *args: str) -> dict:
    import json

    from cohaptic.cli import main

    assert main(["simulate", *args, "--json"]) == 0
    captured = capsys.readouterr()
    return json.loads(captured.out) | {"_stderr": captured.err}


def test_cli_engines_print_the_same_figures(capsys):
    args = ("--session", "two-user-ff-prediction", "--scenario", "push-to-wall",
            "--duration-s", "2.5", "--jitter-ms", "5", "--loss", "0.05", "--seed", "4")
    fast = _cli_json(capsys, *args)
    ref = _cli_json(capsys, *args, "--engine", "reference")
    assert (fast["engine"], ref["engine"]) == ("fast", "reference")
    assert fast["engine_note"] == ref["engine_note"] == "" and not fast["_stderr"]
    for key in ("rms_discrepancy_m", "peak_discrepancy_m", "final_discrepancy_m",
                "rms_user_force_n"):
        assert fast[key] == pytest.approx(ref[key], abs=TOL), key
    for key in ("stable", "channels", "guard_trips", "packets_sent"):
        assert fast[key] == ref[key], key


def test_cli_repeat_reports_mean_and_p95_of_the_seeded_runs(capsys):
    args = ("--session", "three-user", "--scenario", "push-together", "--duration-s", "1.0",
            "--jitter-ms", "15", "--loss", "0.1", "--loss-model", "gilbert")
    batch = _cli_json(capsys, *args, "--repeat", "4", "--seed", "10")
    singles = [_cli_json(capsys, *args, "--seed", str(s)) for s in (10, 11, 12, 13)]
    assert batch["repeat"] == 4 and batch["seeds"] == [10, 11, 12, 13]
    for key in ("rms_discrepancy_m", "peak_discrepancy_m", "rms_user_force_n"):
        values = [s[key] for s in singles]
        assert len(set(values)) > 1, key                      # each run drew its own channel
        assert batch["figures"][key]["mean"] == pytest.approx(np.mean(values), abs=TOL)
        assert batch["figures"][key]["p95"] == pytest.approx(np.percentile(values, 95), abs=TOL)
        assert batch["figures"][key]["max"] == pytest.approx(max(values), abs=TOL)
    assert batch["stable_fraction"] == np.mean([s["stable"] for s in singles])


def test_cli_notes_a_fallback_on_stderr(capsys, monkeypatch):
    _forget_option(monkeypatch, "passivity")
    out = _cli_json(capsys, "--session", "two-user-ff-prediction", "--scenario", "single-push",
                    "--duration-s", "0.3", "--passivity", "on")
    assert out["engine"] == "reference" and "passivity" in out["engine_note"]
    assert out["_stderr"].count("\n") == 1 and "reference engine" in out["_stderr"]


def test_cli_rejects_a_bad_repeat(capsys):
    from cohaptic.cli import main

    assert main(["simulate", "--session", "three-user", "--scenario", "hands-off",
                 "--repeat", "0"]) == 2
    assert "--repeat" in capsys.readouterr().err
