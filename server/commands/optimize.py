"""``cohaptic optimize``: choose coupling gains for a session's delays (thesis Ch 6, 8.2).

Goal programming: minimise f2 + f3 in free motion and contact subject to f1 targets and
spectral radius < δ. Two users: the symmetric six gains; more users: only the newest
(highest-id, or ``--site``) site's gains. The result is a session TOML file that the
simulator and the site servers load unchanged.

Example: sites 144 ms apart (round trip), which gains?
    cohaptic optimize --session two-user-ff-prediction --rtt-ms 144 --out mine.toml
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from ..engine.errors import CohapticError
from . import link_shaping
from .analyze import add_system_arguments, build_session, format_margins, format_result, margin_result

__all__ = ["register", "parse_bound"]


def register(subparsers: Any) -> None:
    """Add the ``optimize`` subcommand and its options to the CLI."""
    p = subparsers.add_parser(
        "optimize", help="choose coupling gains by goal programming (thesis Ch 6)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_system_arguments(p)
    p.add_argument("--rtt-ms", type=float, default=None,
                   help="round-trip delay on every link in ms (half each way)")
    link_shaping.add_profile_file_argument(p)
    p.add_argument("--global", dest="global_search", action="store_true",
                   help="differential evolution over the bounds, then SLSQP (slower)")
    p.add_argument("--site", type=int, default=None,
                   help="with 3+ users: the site whose gains are designed (default: highest id)")
    p.add_argument("--delta", type=float, default=0.99,
                   help="spectral-radius bound of the thesis configurations (default 0.99)")
    p.add_argument("--f1-free", type=float, default=0.6, help="target for f1 in free motion")
    p.add_argument("--f1-contact", type=float, default=0.5, help="target for f1 in contact")
    p.add_argument("--bound", action="append", default=[], metavar="NAME=LO:HI",
                   help="bounds of a gain (k11, ko, ...) or a kind (k_local, b_local, k_copy, "
                        "b_copy, k_user, b_user); repeatable")
    p.add_argument("--time-budget-s", type=float, default=540.0,
                   help="stop the global search after about this long")
    p.add_argument("--seed", type=int, default=0, help="seed of the global search")
    p.add_argument("--maxiter", type=int, default=100, help="SLSQP iterations per run")
    p.add_argument("--objective", choices=("thesis", "squeeze-aware"), default="thesis",
                   help="eq 6.1 (default), or eq 6.1 plus the squeeze measure (both users coupled)")
    add_robust_arguments(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.add_argument("--out", required=True, metavar="FILE.toml", help="where to write the session")
    p.set_defaults(func=run)


def add_robust_arguments(p: argparse.ArgumentParser) -> None:
    """The robust design's options (docs/analysis.md, robust designs)."""
    from ..engine.defaults import DELAY_MARGIN_MS as DEFAULT_MARGIN_MS   # no scipy at start-up

    p.add_argument("--delay-margin-ms", type=float, nargs="?", const=DEFAULT_MARGIN_MS,
                   default=None, metavar="M",
                   help="stable at every round trip in [RTT-M, RTT+M] on the packet grid "
                        f"(alone: {DEFAULT_MARGIN_MS:g} ms, what a real path needs)")
    p.add_argument("--jitter-ms", type=float, default=0.0, metavar="J",
                   help="per-direction jitter (std): the range's upper end grows by 2*sqrt(2)*J")
    p.add_argument("--users", metavar="FILE|arm-range", default=None,
                   help="stable for every hand of this set too (mass, damping, stiffness box)")
    p.add_argument("--free", default="", metavar="kff,kfb",
                   help="also design the feedforward and/or feedback gain (eq 5.8)")
    p.add_argument("--method", choices=("goal", "weighted"), default="goal",
                   help="goal programming (default) or the weighted sum of Ch 4.2")
    p.add_argument("--weights", default="1,1,1", metavar="w1,w2,w3",
                   help="--method weighted: weights of f1, f2, f3 (free + contact)")
    p.add_argument("--robust-delta", type=float, default=0.999,
                   help="radius bound at the robust set's conditions other than the nominal")


def _robust_wanted(args: argparse.Namespace) -> bool:
    return (args.delay_margin_ms is not None or args.users is not None or bool(args.free)
            or args.method != "goal" or args.jitter_ms != 0.0)


def parse_bound(text: str) -> tuple[str, tuple[float, float]]:
    """``NAME=LO:HI`` with 0 <= LO <= HI, else a one-line error."""
    name, sep, rng = text.partition("=")
    lo_s, sep2, hi_s = rng.partition(":")
    try:
        if not (sep and sep2):
            raise ValueError
        lo, hi = float(lo_s), float(hi_s)
    except ValueError:
        raise CohapticError(f"--bound {text!r}: expected NAME=LO:HI") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo < 0 or hi < lo:
        raise CohapticError(f"--bound {text!r}: need 0 <= LO <= HI")
    return name.strip(), (lo, hi)


def run(args: argparse.Namespace) -> int:
    """Run ``cohaptic optimize`` with the parsed ``args``; the exit status."""
    from ..analysis.optimize import Goals, default_design, new_site_design, optimize_gains
    from ..engine.session import session_to_toml

    out = Path(args.out)
    if out.suffix != ".toml":
        raise CohapticError(f"--out must name a .toml file, got {args.out!r}")
    if not 0 < args.delta <= 1:
        raise CohapticError(f"--delta must be in (0, 1], got {args.delta}")
    if args.maxiter < 1:
        raise CohapticError(f"--maxiter must be >= 1, got {args.maxiter}")
    link_shaping.take_profile_file(args, channel=False)
    if args.rtt_ms is not None and not (math.isfinite(args.rtt_ms) and args.rtt_ms > 0):
        raise CohapticError(f"--rtt-ms must be > 0, got {args.rtt_ms}")
    session = build_session(args, scheme_alone=True)
    if args.rtt_ms is not None:
        session = session.with_rtt(args.rtt_ms / 1000.0)
    bounds = dict(parse_bound(b) for b in args.bound)
    design = (new_site_design(session, args.site) if args.site is not None
              else default_design(session))
    goals = Goals(f1_free=args.f1_free, f1_contact=args.f1_contact, delta=args.delta)
    if _robust_wanted(args):
        from .robust_args import run_robust

        result = run_robust(args, session, design, bounds, goals)
    else:
        result = optimize_gains(session, design=design, bounds=bounds, goals=goals,
                                method="global" if args.global_search else "slsqp",
                                time_budget_s=args.time_budget_s, seed=args.seed,
                                maxiter=args.maxiter,
                                progress=not args.no_progress and sys.stderr.isatty(),
                                objective=args.objective)
    best = result.session.replace(
        description=(f"{session.description} Gains by cohaptic optimize ({result.method}): "
                     f"objective {result.objective:.4f}, start {result.start_objective:.4f}.").strip())
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(session_to_toml(best))
    if args.json:
        print(json.dumps({**result.summary(), "out": str(out)}, indent=2))
    else:
        print(_report(result, out))
    return 0 if result.feasible else 1


def _report(result: Any, out: Path) -> str:
    gains = ", ".join(f"{n}={v:.4g}" for n, v in zip(result.names, result.gains))
    start = ", ".join(f"{n}={v:.4g}" for n, v in zip(result.names, result.start_gains))
    ok = "meets" if result.feasible else "does NOT meet"
    return "\n".join([
        f"start:     objective {result.start_objective:.4f} "
        f"({'feasible' if result.start_feasible else 'infeasible'}) {start}",
        f"optimised: objective {result.objective:.4f}, {ok} the constraints; {gains}",
        f"{result.evaluations} evaluations in {result.wall_s:.1f} s ({result.message})",
        format_result(result.session.name, result.evaluation),
        format_margins(margin_result(result.session, None)),
        f"wrote {out}",
    ])
