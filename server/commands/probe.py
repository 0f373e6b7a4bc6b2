"""``cohaptic probe udp://HOST:PORT``: measure a path through a mirror's echo, the way
the thesis's Table 2.1 does (round trip mean/min/max, RFC 3550 jitter, loss,
reordering), print the table and write a network profile (``--out``) that ``site
--link-profile FILE``, ``simulate --link-profile FILE`` and ``optimize --link-profile
FILE`` take."""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
from typing import Any

from ..engine.errors import CohapticError

__all__ = ["register", "format_table"]


def register(subparsers: Any) -> None:
    """Add the ``probe`` subcommand."""
    p = subparsers.add_parser(
        "probe", help="measure a path through a mirror (RTT, jitter, loss, reordering)",
        description="Send probe packets at --rate-hz for --seconds through a cohaptic "
                    "mirror's echo and measure the round trip (thesis Table 2.1).")
    p.add_argument("target", metavar="udp://HOST:PORT", help="the mirror")
    p.add_argument("--token-file", required=True, metavar="F", help="the mirror token's file")
    p.add_argument("--rate-hz", type=float, default=125.0, metavar="HZ",
                   help="probe packets per second (default 125, the thesis's packet rate)")
    p.add_argument("--seconds", type=float, default=30.0, metavar="S")
    p.add_argument("--out", default=None, metavar="FILE.toml", help="write the network profile")
    p.add_argument("--through-mirror", action="store_true",
                   help="write the profile of a link between two sites each as far from the "
                        "mirror as this host (twice the round trip, jitter x sqrt 2, the loss "
                        "of two paths): what --via gives two such sites")
    p.set_defaults(func=run)


def format_table(target: str, stats: Any) -> str:
    """The measured path as a small table (ms, %)."""
    def ms(v: float) -> str:
        return "-" if math.isnan(v) else f"{v * 1e3:.2f}"
    rows = [("path", target), ("sent / received", f"{stats.sent} / {stats.received}"),
            ("RTT mean / min / max (ms)",
             f"{ms(stats.rtt_mean_s)} / {ms(stats.rtt_min_s)} / {ms(stats.rtt_max_s)}"),
            ("RTT median (ms)", ms(stats.rtt_median_s)),
            ("jitter, RFC 3550 (ms)", ms(stats.jitter_s)),
            ("loss (%)", f"{stats.loss * 100:.2f}"),
            ("reordered", str(stats.reordered))]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def run(args: argparse.Namespace) -> int:
    from ..mirror.client import MirrorUnreachable, parse_udp_url, probe
    from ..netpath.profile import profile_from_stats, through_mirror, write_path_profile
    from ..security.tokens import load_token

    try:
        host, port = parse_udp_url(args.target)
    except ValueError as exc:
        raise CohapticError(str(exc)) from None
    if not (math.isfinite(args.rate_hz) and 1.0 <= args.rate_hz <= 1000.0):
        raise CohapticError(f"--rate-hz: in [1, 1000], got {args.rate_hz!r}")
    if not (math.isfinite(args.seconds) and 0.0 < args.seconds <= 3600.0):
        raise CohapticError(f"--seconds: in (0, 3600], got {args.seconds!r}")
    token, _ = load_token(args.token_file)
    try:
        stats = asyncio.run(probe(host, port, token, rate_hz=args.rate_hz, seconds=args.seconds))
    except (MirrorUnreachable, OSError) as exc:
        print(f"cohaptic probe: {exc}", file=sys.stderr)
        return 1
    print(format_table(args.target, stats))
    if stats.received == 0:
        print(f"cohaptic probe: {args.target}: registered, but no probe came back",
              file=sys.stderr)
        return 1
    if args.out:
        profile = profile_from_stats(f"probe {args.target}", stats, args.rate_hz)
        if args.through_mirror:
            profile = through_mirror(profile)
        path = write_path_profile(args.out, profile, {"target": args.target, **stats.as_dict()})
        print(f"profile: {path}")
    return 0
