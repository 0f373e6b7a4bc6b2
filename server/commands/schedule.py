"""``cohaptic schedule``: a gain schedule over round trip, written as a table a session loads.

Per band of round trip, the design that scores best (eq 6.1) among those the linear
model calls stable (radii < δ). Candidates are ``--designs`` (presets or session files,
each a whole design) or, without it, gains re-optimised by SLSQP at every delay for
each scheme, warm-started from the neighbouring delay. Bands meet on the model's grid
(16 ms at 8 ms packets), carry a hold range (hysteresis) and, where nothing is stable,
``backstop``. Writes the TOML table (``--out``) and a plot of gains and objective.

    cohaptic schedule --session two-user-prediction --rtt-ms 0:640:16 \\
        --designs two-user-prediction,two-user-ff-prediction,two-user-no-prediction \\
        --out schedule.toml
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from ..engine.errors import CohapticError

__all__ = ["register", "reoptimized_candidates", "run"]


def register(sub: Any) -> None:
    """Add the ``schedule`` subcommand and its options to the CLI."""
    p = sub.add_parser("schedule", help="a gain schedule over round trip (TOML + PNG)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--session", required=True, help="preset name or session TOML file")
    p.add_argument("--rtt-ms", default="0:640:16", metavar="START:STOP:STEP",
                   help="round trips in ms, STOP included (default 0:640:16)")
    p.add_argument("--designs", default=None,
                   help="comma-separated presets or session files to choose among "
                        "(default: re-optimise every scheme at every delay)")
    p.add_argument("--schemes", default="distributed,predictive,ff-predictive",
                   help="schemes to re-optimise (without --designs)")
    p.add_argument("--objective", choices=("thesis", "squeeze-aware"), default="thesis",
                   help="what ranks the stable designs: eq 6.1, or eq 6.1 plus the squeeze "
                        "measure (docs/beyond.md §4)")
    p.add_argument("--delta", type=float, default=None, help="radius bound δ (default 0.99)")
    p.add_argument("--hysteresis-ms", type=float, default=None,
                   help="how far past a band's edge its design is held (default 16 ms)")
    p.add_argument("--maxiter", type=int, default=30, help="SLSQP iterations per delay")
    p.add_argument("--out", type=Path, default=Path("schedule.toml"), help="the table to write")
    p.add_argument("--plot", type=Path, default=None,
                   help="PNG of gains and objective against delay (default: beside --out)")
    p.add_argument("--no-plot", action="store_true", help="write no plot")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def _designs(text: str, base) -> list:
    from ..analysis.schedule import candidate_of, session_key
    from ..engine.session import load_session

    out = []
    for name in (x.strip() for x in text.split(",")):
        if not name:
            continue
        s = load_session(name)
        if session_key(s) != session_key(base):
            raise CohapticError(f"--designs: {name!r} is not a design of session {base.name!r} "
                                "(masses, periods, sites or topology differ)")
        out.append(candidate_of(s, Path(name).stem))
    if not out:
        raise CohapticError("--designs: name at least one preset or session file")
    return out


def reoptimized_candidates(base, schemes: list[str], rtts_s: list[float], *, maxiter: int,
                           objective: str = "thesis", progress: bool = False) -> dict[float, list]:
    """Per round trip, one candidate per scheme: SLSQP at that delay, warm-started from
    the neighbouring (shorter) delay's answer (the first from ``base``'s gains)."""
    from ..analysis.optimize import optimize_gains
    from ..analysis.schedule import candidate_of

    out: dict[float, list] = {r: [] for r in rtts_s}
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(schemes) * len(rtts_s), desc="re-optimising", unit="delay",
                   leave=False, file=sys.stderr)
    try:
        for scheme in schemes:
            start = base.with_scheme(scheme)
            for rtt in rtts_s:
                res = optimize_gains(start.with_rtt(rtt), method="slsqp", maxiter=maxiter,
                                     objective=objective)
                out[rtt].append(candidate_of(res.session, f"{scheme} @ {rtt * 1e3:g} ms"))
                start = res.session
                if bar is not None:
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return out


def run(args: argparse.Namespace) -> int:
    """Run ``cohaptic schedule``; the exit status."""
    from ..analysis.schedule import (
        DEFAULT_HYSTERESIS_S,
        build_schedule,
        describe,
        grid_rtts_s,
    )
    from ..analysis.schedule_table import schedule_to_toml
    from ..analysis.stability import DEFAULT_DELTA
    from ..engine.session import SCHEMES, load_session

    base = load_session(args.session)
    try:
        lo, hi, step = (float(x) for x in args.rtt_ms.split(":"))
    except ValueError:
        raise CohapticError(f"--rtt-ms {args.rtt_ms!r}: expected START:STOP:STEP") from None
    if not (math.isfinite(step) and step > 0):
        raise CohapticError(f"--rtt-ms {args.rtt_ms!r}: STEP must be > 0")
    delta = DEFAULT_DELTA if args.delta is None else args.delta
    if not (math.isfinite(delta) and 0 < delta <= 1):
        raise CohapticError(f"--delta: must be in (0, 1], got {args.delta}")
    hyst = DEFAULT_HYSTERESIS_S if args.hysteresis_ms is None else args.hysteresis_ms / 1e3
    rtts = grid_rtts_s(base, lo, hi, step)
    t0 = time.perf_counter()
    if args.designs:
        cands: Any = _designs(args.designs, base)
    else:
        schemes = [s.strip() for s in args.schemes.split(",") if s.strip()]
        bad = [s for s in schemes if s not in SCHEMES or s == "centralized"]
        if bad or not schemes:
            raise CohapticError(f"--schemes: unknown or unmodelled scheme {bad[0] if bad else ''!r}")
        if args.maxiter < 1:
            raise CohapticError(f"--maxiter: must be >= 1, got {args.maxiter}")
        table = reoptimized_candidates(base, schemes, rtts, maxiter=args.maxiter,
                                       objective=args.objective, progress=sys.stderr.isatty())
        cands = lambda rtt: table[rtt]
    schedule = build_schedule(base, cands, rtts, delta=delta, hysteresis_s=hyst,
                              objective=args.objective)
    wall = time.perf_counter() - t0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(schedule_to_toml(schedule))
    plot = None
    if not args.no_plot:
        from ..analysis.schedule_plot import plot_schedule
        plot = plot_schedule(schedule, args.plot or args.out.with_suffix(".png"))
    summary = {"session": base.name, "session_key": schedule.key, "rows": len(schedule.rows),
               "switch_points": schedule.switches_possible, "grid_points": len(rtts),
               "wall_s": wall, "out": str(args.out), "plot": str(plot) if plot else None,
               "bands": list(describe(schedule))}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{base.name}: {len(schedule.rows)} rows over {len(rtts)} round trips "
              f"({rtts[0] * 1e3:g}-{rtts[-1] * 1e3:g} ms)")
        for line in summary["bands"]:
            print(f"  {line}")
        print(f"  table in {args.out}" + (f", plot in {plot}" if plot else "")
              + f" ({wall:.1f} s)")
    return 0
