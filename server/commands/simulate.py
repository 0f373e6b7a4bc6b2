"""``cohaptic simulate``: run a scenario through the deterministic multi-site simulator."""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

from ..engine.errors import CohapticError, SessionError
from ..jsonsafe import finite_or_none
from . import link_shaping

__all__ = ["register", "simulate"]


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``simulate`` subcommand and its options to the CLI."""
    from ..engine.scenarios import SCENARIOS
    from ..engine.session import SCHEMES

    p = sub.add_parser("simulate", help="simulate a session and scenario faster than real time",
                       description="Deterministic multi-site simulation (no network, no clock).")
    p.add_argument("--session", required=True, help="preset name or session TOML file")
    p.add_argument("--scenario", required=True, choices=SCENARIOS)
    p.add_argument("--scheme", choices=SCHEMES, help="override the session's scheme")
    p.add_argument("--rtt-ms", type=float, help="the same round trip on every link (ms)")
    p.add_argument("--jitter-ms", type=float, help="delay jitter, standard deviation (ms)")
    link_shaping.add_profile_file_argument(p)
    p.add_argument("--loss", type=float, help="packet loss probability in [0, 1)")
    p.add_argument("--loss-model", choices=("bernoulli", "gilbert"), default=None,
                   help="independent losses or Gilbert-Elliott bursts (default bernoulli)")
    p.add_argument("--burst-packets", type=float, default=None, help="mean loss burst length")
    p.add_argument("--delay-scale", type=float, metavar="K",
                   help="every link's one-way delay times K, gains unchanged")
    p.add_argument("--passivity", choices=("on", "off"),
                   help="time-domain passivity backstop on every coupler (docs/beyond.md)")
    p.add_argument("--deadband", type=float, metavar="FRACTION",
                   help="perceptual deadband on the peer links, Weber fraction in [0, 1)")
    p.add_argument("--force-predictor", choices=("constant", "linear", "coupled"),
                   help="the predictor's force over the horizon: held (eq 5.5), extrapolated, or the couplers' following the copy")
    p.add_argument("--users", choices=("impedance", "linear"), default="impedance",
                   help="simulated hands with arm impedance, or the thesis's pure masses")
    p.add_argument("--duration-s", type=float, help="simulated time (default per scenario)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the channel's draws; with --repeat K, runs use S, S+1, ... S+K-1")
    p.add_argument("--repeat", type=int, default=1, metavar="K",
                   help="K seeded runs (jitter and loss drawn per run): mean and p95 of each figure")
    p.add_argument("--engine", choices=("fast", "reference"), default="fast",
                   help="the compiled fast engine (default) or the reference Python engine; "
                        "both give the same answer")
    p.add_argument("--drift", metavar="RTT_MS,...|TIME_S:RTT_MS,...",
                   help="every link's round trip drifts: ramps through RTTs spread over the run "
                        "(80,480,80), or through explicit points (0:80,30:80,30:480 steps at 30 s)")
    p.add_argument("--follow", metavar="SCHEDULE.toml|auto",
                   help="with --drift: follow a gain schedule (cohaptic schedule), or 'auto': the "
                        "session's design where the model calls it stable, the backstop elsewhere")
    p.add_argument("--out", type=Path, help="directory for trace.csv, summary.json and PNG plots")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def _apply_overrides(session, args: argparse.Namespace):
    link_shaping.take_profile_file(args, channel=True)
    if args.scheme:
        session = session.with_scheme(args.scheme)
    if args.rtt_ms is not None:
        if not math.isfinite(args.rtt_ms) or args.rtt_ms < 0:
            raise SessionError("--rtt-ms", f"must be a finite round trip >= 0, got {args.rtt_ms}")
        one_way_ticks = round(args.rtt_ms / 2e3 / session.control_period_s)
        session = session.with_rtt(2 * one_way_ticks * session.control_period_s)
    session = apply_beyond_options(session, args)
    channel: dict[str, Any] = {}
    if args.jitter_ms is not None:
        if not math.isfinite(args.jitter_ms) or args.jitter_ms < 0:
            raise SessionError("--jitter-ms", f"must be >= 0, got {args.jitter_ms}")
        channel["jitter_s"] = args.jitter_ms / 1e3
    if args.loss is not None:
        if not 0.0 <= args.loss < 1.0:
            raise SessionError("--loss", f"must be a probability in [0, 1), got {args.loss}")
        channel["loss"] = args.loss
    if args.loss_model:
        channel["loss_model"] = args.loss_model
    if args.burst_packets is not None:
        if not args.burst_packets >= 1.0:
            raise SessionError("--burst-packets", f"must be >= 1, got {args.burst_packets}")
        channel["mean_burst_packets"] = args.burst_packets
    return session.with_channel(**channel) if channel else session


def apply_beyond_options(session, args: argparse.Namespace):
    """``--delay-scale``, ``--passivity``, ``--deadband``, ``--force-predictor`` (docs/beyond.md)."""
    import dataclasses

    if getattr(args, "delay_scale", None) is not None:
        session = session.with_delay_scale(args.delay_scale)
    if getattr(args, "passivity", None) is not None:
        session = session.replace(passivity=dataclasses.replace(
            session.passivity, enabled=args.passivity == "on"))
    if getattr(args, "deadband", None) is not None:
        if not 0.0 <= args.deadband < 1.0:
            raise SessionError("--deadband", f"must be a fraction in [0, 1), got {args.deadband}")
        session = session.replace(deadband=dataclasses.replace(session.deadband, fraction=args.deadband))
    if getattr(args, "force_predictor", None) is not None:
        session = session.replace(force_predictor=args.force_predictor)
    return session


def simulate(session, scenario: str, *, engine: str = "fast", duration_s: float | None = None,
             seed: int = 0, users: str = "impedance", repeat: int = 1) -> dict[str, Any]:
    """The figures of ``cohaptic simulate --json`` for ``session`` (a Session) as a dict.

    ``repeat`` = 1: one run's summary (discrepancy rms/peak/final in m, user force rms in N,
    stable, channels, guard trips...). ``repeat`` = K > 1: K runs with seeds seed..seed+K-1
    and, under ``figures``, the mean/p95/min/max of each figure over them (plus
    ``stable_fraction``, ``unstable_seeds`` and compact per-run ``runs``). Either way
    ``engine`` says which engine ran and ``engine_note`` why it is not the one asked for.
    """
    return _simulate(session, scenario, engine=engine, duration_s=duration_s, seed=seed,
                     users=users, repeat=repeat)[0]


def _simulate(session, scenario: str, *, engine: str, duration_s: float | None, seed: int,
              users: str, repeat: int) -> tuple[dict[str, Any], list]:
    from ..engine.fast import fast_unavailable_reason, run_batch, warm_up
    from ..engine.fast.batch import batch_summary

    if isinstance(repeat, bool) or not isinstance(repeat, int) or repeat < 1:
        raise CohapticError(f"--repeat: must be a whole number >= 1, got {repeat!r}")
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise CohapticError(f"--duration-s: must be > 0, got {duration_s}")
    startup = warm_up() if engine == "fast" and not fast_unavailable_reason(session) else 0.0
    t0 = time.perf_counter()
    results, note = run_batch(session, scenario, seeds=[seed + r for r in range(repeat)],
                              engine=engine, duration_s=duration_s, user_model=users)
    wall = time.perf_counter() - t0
    for r in results:
        r.wall_seconds = wall / len(results)
    runs = [r.summary() for r in results]
    summary = runs[0] if repeat == 1 else batch_summary(runs)
    summary["wall_seconds"] = wall
    summary["startup_seconds"] = startup     # the fast kernel's compile or cache load
    summary["realtime_factor"] = summary["sim_seconds"] / wall if wall > 0 else 0.0
    summary["engine"] = "reference" if note or engine == "reference" else "fast"
    summary["engine_note"] = note
    return finite_or_none(summary), results


def run(args: argparse.Namespace) -> int:
    """Run ``cohaptic simulate`` with the parsed ``args``; the exit status."""
    import sys

    from ..engine.session import load_session

    session = _apply_overrides(load_session(args.session), args)
    if args.drift is not None or args.follow is not None:
        return _run_drift(session, args)
    summary, results = _simulate(session, args.scenario, engine=args.engine,
                                 duration_s=args.duration_s, seed=args.seed, users=args.users,
                                 repeat=args.repeat)
    if summary["engine_note"]:
        print(f"cohaptic simulate: note: {summary['engine_note']}; ran on the reference engine",
              file=sys.stderr)
    if args.out:
        if args.repeat == 1:
            _write_outputs(args.out, results[0], summary)
        else:
            args.out.mkdir(parents=True, exist_ok=True)
            (args.out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False))
        summary["out"] = str(args.out)
    if args.json:
        print(json.dumps(summary, allow_nan=False))
    elif args.repeat == 1:
        _print_human(summary)
    else:
        _print_batch(summary)
    return 0


def _run_drift(session, args: argparse.Namespace) -> int:
    """``--drift`` (and ``--follow``): a run whose round trip drifts (reference engine)."""
    from ..analysis.schedule_follow import run_drift
    from ..analysis.schedule_table import load_schedule
    from ..engine.drift import DriftProfile

    if args.drift is None:
        raise CohapticError("--follow needs --drift (the schedule follows a drifting round trip)")
    if args.repeat != 1:
        raise CohapticError("--drift runs one seed at a time (no --repeat)")
    duration = 90.0 if args.duration_s is None else args.duration_s
    profile = DriftProfile.parse(args.drift, duration)
    schedule, mode = None, "fixed"
    if args.follow is not None:
        mode = "schedule"
        schedule = None if args.follow == "auto" else load_schedule(args.follow)
    elif session.passivity.enabled:
        mode = "backstop"
        session = session.replace(force_predictor="coupled")
    result = run_drift(session, args.scenario, profile, mode=mode, schedule=schedule,
                       duration_s=duration, seed=args.seed, user_model=args.users)
    summary = finite_or_none({**result.summary, "switch_log": result.switch_log})
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False))
    if args.json:
        print(json.dumps(summary, allow_nan=False))
        return 0
    s = summary
    verdict = "stable" if s["stable"] else f"UNSTABLE ({s['stability_reason']})"
    print(f"{s['session']} / {s['scenario']} / drift {args.drift} / {mode}: {verdict}")
    print(f"  copy discrepancy: rms {1e3 * (s['rms_discrepancy_m'] or 0):.3f} mm, "
          f"peak {1e3 * (s['peak_discrepancy_m'] or 0):.3f} mm; user force rms "
          f"{s['rms_user_force_n'] or 0:.3f} N; guard trips {s['guard_trips']}")
    print(f"  switches {s['switches']}, backstop engaged {100 * (s['backstop_fraction'] or 0):.0f} % "
          f"of the run")
    for e in result.switch_log:
        print(f"    {e['t_s']:7.2f} s  {e['reason']}")
    return 0


def _write_outputs(out: Path, result, summary: dict) -> None:
    from ..engine.trace import write_csv
    from ..trace_plots import plot_trace

    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "trace.csv", result.trace.columns, result.trace.table)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False))
    s = result.session
    resting = (s.wall.surface_y_m + s.box.half_extents_m[1]
               if result.scenario == "push-to-wall" else None)
    plot_trace(result.trace.columns, result.trace.table, s.site_ids, out,
               title=f"{s.name} ({s.scheme}), {result.scenario}", resting_y_m=resting)


def _print_batch(s: dict) -> None:
    f = s["figures"]
    print(f"{s['session']} / {s['scheme']} / {s['scenario']}: {s['repeat']} runs, seeds "
          f"{s['seeds'][0]}..{s['seeds'][-1]}, {100 * s['stable_fraction']:.0f} % stable")
    for key, label, unit, scale in (("rms_discrepancy_m", "copy discrepancy rms", "mm", 1e3),
                                    ("peak_discrepancy_m", "copy discrepancy peak", "mm", 1e3),
                                    ("final_discrepancy_m", "copy discrepancy final", "mm", 1e3),
                                    ("rms_user_force_n", "user force rms", "N", 1.0)):
        print(f"  {label}: mean {scale * (f[key]['mean'] or 0):.3f} {unit}, "
              f"p95 {scale * (f[key]['p95'] or 0):.3f} {unit}")
    print(f"  {s['sim_seconds']:.2f} s simulated in {s['wall_seconds']:.2f} s "
          f"({s['realtime_factor'] or 0:.1f}x real time, {s['engine']} engine)")
    if "out" in s:
        print(f"  summary in {s['out']}/summary.json")


def _print_human(s: dict) -> None:
    verdict = "stable" if s["stable"] else f"UNSTABLE ({s['stability_reason']})"
    print(f"{s['session']} / {s['scheme']} / {s['scenario']}: {verdict}")
    print(f"  copy discrepancy: rms {1e3 * (s['rms_discrepancy_m'] or 0):.3f} mm, "
          f"peak {1e3 * (s['peak_discrepancy_m'] or 0):.3f} mm, "
          f"final {1e3 * (s['final_discrepancy_m'] or 0):.3f} mm")
    print(f"  user force rms {s['rms_user_force_n'] or 0:.3f} N")
    if "packets_sent" in s:
        extra = (f", passivity dissipated {s['passivity_dissipated_j'] or 0:.4f} J"
                 if "passivity_dissipated_j" in s else "")
        print(f"  {s['packets_sent']} packets sent{extra}")
    print(f"  {s['sim_seconds']:.2f} s simulated in {s['wall_seconds']:.2f} s "
          f"({s['realtime_factor'] or 0:.1f}x real time)")
    if "out" in s:
        print(f"  outputs in {s['out']}/ (trace.csv, summary.json, positions.png, forces.png)")
