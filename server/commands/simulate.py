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

__all__ = ["register"]


def register(sub: argparse._SubParsersAction) -> None:
    from ..engine.scenarios import SCENARIOS
    from ..engine.session import SCHEMES

    p = sub.add_parser("simulate", help="simulate a session and scenario faster than real time",
                       description="Deterministic multi-site simulation (no network, no clock).")
    p.add_argument("--session", required=True, help="preset name or session TOML file")
    p.add_argument("--scenario", required=True, choices=SCENARIOS)
    p.add_argument("--scheme", choices=SCHEMES, help="override the session's scheme")
    p.add_argument("--rtt-ms", type=float, help="the same round trip on every link (ms)")
    p.add_argument("--jitter-ms", type=float, help="delay jitter, standard deviation (ms)")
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
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, help="directory for trace.csv, summary.json and PNG plots")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def _apply_overrides(session, args: argparse.Namespace):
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


def run(args: argparse.Namespace) -> int:
    from ..engine.session import load_session
    from ..engine.simulator import run_scenario

    if args.duration_s is not None and not (math.isfinite(args.duration_s) and args.duration_s > 0):
        raise CohapticError(f"--duration-s: must be > 0, got {args.duration_s}")
    session = _apply_overrides(load_session(args.session), args)
    t0 = time.perf_counter()
    result = run_scenario(session, args.scenario, duration_s=args.duration_s, seed=args.seed,
                          user_model=args.users)
    result.wall_seconds = time.perf_counter() - t0
    summary = finite_or_none(result.summary())
    if args.out:
        _write_outputs(args.out, result, summary)
        summary["out"] = str(args.out)
    if args.json:
        print(json.dumps(summary, allow_nan=False))
    else:
        _print_human(summary)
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


def _print_human(s: dict) -> None:
    verdict = "stable" if s["stable"] else f"UNSTABLE ({s['stability_reason']})"
    print(f"{s['session']} / {s['scheme']} / {s['scenario']}: {verdict}")
    print(f"  copy discrepancy: rms {1e3 * (s['rms_discrepancy_m'] or 0):.3f} mm, "
          f"peak {1e3 * (s['peak_discrepancy_m'] or 0):.3f} mm, "
          f"final {1e3 * (s['final_discrepancy_m'] or 0):.3f} mm")
    print(f"  user force rms {s['rms_user_force_n'] or 0:.3f} N")
    print(f"  {s['sim_seconds']:.2f} s simulated in {s['wall_seconds']:.2f} s "
          f"({s['realtime_factor'] or 0:.1f}x real time)")
    if "out" in s:
        print(f"  outputs in {s['out']}/ (trace.csv, summary.json, positions.png, forces.png)")
