"""``cohaptic analyze``: transparency measures and stability of a session's linear model.

Two ways to name the system: a session (``--session NAME|FILE``), or the thesis's
symmetric two-user case from its gain vector y (Ch 4.2): ``--scheme NAME --delay-samples
n --gains k11,b11,ko,bo,k12,b12`` with n the one-way delay in packet periods. Options
given with ``--session`` override that session.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

from ..engine.errors import CohapticError

__all__ = ["register", "build_session", "parse_gains"]

_SCHEME_PRESETS = {
    "distributed": "two-user-no-prediction",
    "predictive": "two-user-prediction",
    "ff-predictive": "two-user-ff-prediction",
}
GAIN_NAMES = ("k11", "b11", "ko", "bo", "k12", "b12")


def register(subparsers: Any) -> None:
    """Add the ``analyze`` subcommand and its options to the CLI."""
    p = subparsers.add_parser(
        "analyze", help="f1-f3 and spectral radii of a session's linear model (thesis Ch 4-6)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_system_arguments(p)
    p.add_argument("--forcing-site", type=int, default=None,
                   help="user who pushes for h and g, whose copy is disturbed for d "
                        "(default: highest site id)")
    p.add_argument("--band-rad-s", type=float, default=10.0,
                   help="upper end of the frequency band the measures average over (rad/s)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--users", metavar="FILE|arm-range", default=None,
                   help="also the worst spectral radius over a set of hands (arm-range: mass "
                        "0.1-1 kg, damping 0-10 N*s/m, stiffness 0-300 N/m; docs/analysis.md)")
    p.add_argument("--plots", metavar="DIR", default=None,
                   help="write Bode-style PNGs of h, g_i, d_i (Figs 6.1-6.3) into DIR")
    p.add_argument("--compare", metavar="S1,S2,...", default=None,
                   help="several schemes (applied to --session, else each scheme's preset) "
                        "or sessions side by side; with --plots their responses overlaid in "
                        "one figure each (Figs 6.1-6.3, 8.2-8.4)")
    p.set_defaults(func=run)


def add_system_arguments(p: argparse.ArgumentParser) -> None:
    """The options that name a session or the thesis's two-user system (shared by optimize)."""
    p.add_argument("--session", metavar="NAME|FILE", default=None,
                   help="a preset name or a session TOML file")
    p.add_argument("--scheme", default=None,
                   help="distributed, predictive or ff-predictive (overrides the session's)")
    p.add_argument("--delay-samples", type=int, default=None, metavar="n",
                   help="one-way delay in packet periods on every link (n >= 1)")
    p.add_argument("--gains", default=None, metavar="k11,b11,ko,bo,k12,b12",
                   help="the symmetric two-user gain vector y of thesis Ch 4.2")


def parse_gains(text: str) -> list[float]:
    """Six comma-separated non-negative finite numbers, else a one-line error."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != len(GAIN_NAMES):
        raise CohapticError(f"--gains needs {len(GAIN_NAMES)} values "
                            f"({','.join(GAIN_NAMES)}), got {len(parts)}")
    values = []
    for name, part in zip(GAIN_NAMES, parts):
        try:
            v = float(part)
        except ValueError:
            raise CohapticError(f"--gains: {name} is not a number: {part!r}") from None
        if not math.isfinite(v) or v < 0:
            raise CohapticError(f"--gains: {name} must be a finite number >= 0, got {part}")
        values.append(v)
    return values


def build_session(args: argparse.Namespace, *, scheme_alone: bool = False):
    """The session the options describe (see the module docstring).

    ``scheme_alone``: ``--scheme`` without ``--session`` starts from that scheme's
    Table 6.2 preset (optimize does; analyze needs the whole gain vector).
    """
    from ..analysis.model import MODELLED_SCHEMES
    from ..analysis.optimize import symmetric_design
    from ..engine.session import load_session

    if args.scheme is not None and args.scheme not in MODELLED_SCHEMES:
        raise CohapticError(f"unknown scheme {args.scheme!r}; choose one of "
                            f"{', '.join(MODELLED_SCHEMES)}")
    whole_vector = args.gains is not None and args.delay_samples is not None
    if args.session is None and (args.scheme is None or not (whole_vector or scheme_alone)):
        raise CohapticError("give --session NAME|FILE, or all of --scheme, "
                            "--delay-samples and --gains")
    if args.delay_samples is not None and args.delay_samples < 1:
        raise CohapticError(f"--delay-samples must be >= 1 packet period, got {args.delay_samples}")
    gains = parse_gains(args.gains) if args.gains is not None else None
    session = load_session(args.session or _SCHEME_PRESETS[args.scheme])
    if args.scheme is not None and args.scheme != session.scheme:
        session = session.with_scheme(args.scheme)
    if args.delay_samples is not None:
        periods = {ln.packet_period_s for ln in session.links}
        if len(periods) != 1:
            raise CohapticError("--delay-samples needs one packet period on every link")
        session = session.with_rtt(2 * args.delay_samples * periods.pop())
    if gains is not None:
        import numpy as np

        session = symmetric_design(session).apply(session, np.array(gains))
    return session


def run(args: argparse.Namespace) -> int:
    """Run ``cohaptic analyze`` with the parsed ``args``; the exit status."""
    from ..analysis.evaluate import evaluate
    from ..analysis.measures import Band

    if not (args.band_rad_s > 0 and math.isfinite(args.band_rad_s)):
        raise CohapticError(f"--band-rad-s must be > 0, got {args.band_rad_s}")
    if args.compare is not None:
        return run_compare(args, Band(hi_rad_s=args.band_rad_s))
    session = build_session(args)
    if args.forcing_site is not None and args.forcing_site not in session.site_ids:
        raise CohapticError(f"--forcing-site: site {args.forcing_site} does not exist")
    band = Band(hi_rad_s=args.band_rad_s)
    hands = None
    if args.users is not None:
        from ..analysis.robust import parse_hand_set

        hands = parse_hand_set(args.users)
    result = evaluate(session, forcing_site=args.forcing_site, band=band)
    from ..analysis.model import mixed_periods

    if not mixed_periods(session):   # the margins scan one packet grid (analysis/margins.py)
        result.update(margin_result(session, args.forcing_site, hands))
    if args.plots:
        from ..analysis.plots import plot_responses

        for path in plot_responses(session, args.plots, forcing_site=args.forcing_site, band=band):
            print(f"wrote {path}", file=sys.stderr)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(format_result(session.name, result))
        if "delay_margin" in result:
            print(format_margins(result))
    return 0


def compare_sessions(args: argparse.Namespace) -> list[Any]:
    """The sessions ``--compare`` names: a scheme (on ``--session``, else on that scheme's
    preset; ``centralized`` on the no-prediction one) or a preset name or file each."""
    from ..analysis.model import MODELLED_SCHEMES
    from ..engine.session import load_session

    items = [x.strip() for x in args.compare.split(",")]
    if len(items) < 2 or not all(items):
        raise CohapticError(f"--compare needs two or more comma-separated schemes or sessions, "
                            f"got {args.compare!r}")
    out = []
    for item in items:
        if item in MODELLED_SCHEMES:
            base = load_session(args.session or _SCHEME_PRESETS.get(item, "two-user-no-prediction"))
            out.append(base.with_scheme(item))
        else:
            out.append(load_session(item))
    return out


def run_compare(args: argparse.Namespace, band: Any) -> int:
    """``analyze --compare``: each session's table, and the overlaid figures."""
    from ..analysis.evaluate import evaluate

    sessions = compare_sessions(args)
    results = {}
    for s in sessions:
        if args.forcing_site is not None and args.forcing_site not in s.site_ids:
            raise CohapticError(f"--forcing-site: site {args.forcing_site} is not in {s.name}")
        results[f"{s.name} ({s.scheme})"] = evaluate(s, forcing_site=args.forcing_site, band=band)
    if args.plots:
        from ..analysis.plots import plot_comparison

        for path in plot_comparison(sessions, args.plots, forcing_site=args.forcing_site, band=band):
            print(f"wrote {path}", file=sys.stderr)
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        print("\n".join(format_result(name, r) for name, r in results.items()))
    return 0


def margin_result(session: Any, forcing_site: int | None, hands: Any = None) -> dict[str, Any]:
    """``{"delay_margin": {check: …}}`` and, given a hand set, ``{"hands": …}``."""
    from ..analysis.margins import delay_margins

    out: dict[str, Any] = {"delay_margin": {
        c: m.as_dict() for c, m in delay_margins(session, forcing_site=forcing_site).items()}}
    if hands is not None:
        from ..analysis.robust import worst_over_hands

        out["hands"] = worst_over_hands(session, hands, forcing_site=forcing_site)
    return out


def format_margins(result: dict[str, Any]) -> str:
    """The delay margins (and the hand set's worst radius) as lines under the table."""
    from ..analysis.margins import DelayMargin

    m = {c: DelayMargin(**v) for c, v in result["delay_margin"].items()}
    lines = [f"stable round trips (design {m['thesis'].design_rtt_ms:g} ms): "
             f"{m['thesis'].text()} (forcing user / no user), "
             f"{m['all_users'].text()} (every user coupled as well)"]
    h = result.get("hands")
    if h:
        lines.append(f"hands {h['hands']} ({h['points']} points): worst radius "
                     f"{h['forcing_user']['radius']:.4f} forcing user, "
                     f"{h['all_users']['radius']:.4f} every user coupled")
    return "\n".join(lines)


def format_result(name: str, result: dict[str, Any]) -> str:
    """A small human-readable table of the --json structure."""
    lines = [f"{name}:", f"{'':10}{'f1':>8}{'f2':>8}{'f3':>8}   spectral radius "
             "(all users / forcing user / no user)"]
    for env in ("free", "contact"):
        r = result[env]
        rho = r["spectral_radius"]
        lines.append(f"{env:10}{r['f1']:8.3f}{r['f2']:8.3f}{r['f3']:8.3f}   "
                     f"{rho['all_users']:.4f} / {rho['forcing_user']:.4f} / {rho['no_user']:.4f}")
    return "\n".join(lines)
