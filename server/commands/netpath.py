"""``cohaptic netpath``: delay in the kernel's packet path (``delay``), and the sweep of
network namespaces and links left by killed ``SiteNet`` runs (``sweep``). Linux, root."""

from __future__ import annotations

import argparse
import math
from typing import Any

from ..engine.errors import CohapticError

__all__ = ["register"]


def register(subparsers: Any) -> None:
    """Add ``netpath delay`` and ``netpath sweep`` to the CLI."""
    p = subparsers.add_parser(
        "netpath", help="delay packets in the kernel's path (NFQUEUE) where there is no netem",
        description="Kernel-path delay (docs/bridge.md): iptables queues a link direction's "
                    "packets (-j NFQUEUE --queue-num N) and this program holds each one its "
                    "one-way delay, in order.")
    sub = p.add_subparsers(dest="netpath_command", metavar="ACTION", required=True)
    d = sub.add_parser("delay", help="hold each packet of NFQUEUE queue(s) D ms, then accept it",
                       description="Hold each packet of the queue(s) its delay, never reordering; "
                                   "prints a 'ready' line once bound, its stats at exit (SIGTERM).")
    d.add_argument("--queue", type=int, action="append", required=True, metavar="N",
                   help="NFQUEUE number (repeat with one --delay-ms each)")
    d.add_argument("--delay-ms", type=float, action="append", required=True, metavar="D",
                   help="one-way delay of the matching --queue, ms")
    d.add_argument("--jitter-ms", type=float, default=0.0, metavar="J",
                   help="jitter (normal, std dev) of each delay, ms; order is kept [0]")
    d.add_argument("--loss", type=float, default=0.0, metavar="P",
                   help="drop each packet with probability P here (a kernel rule, "
                        "iptables -m statistic, is the other way) [0]")
    d.add_argument("--seed", type=int, default=None, help="seed of the jitter and loss draws")
    d.add_argument("--no-realtime", action="store_true", help="do not ask for SCHED_FIFO")
    d.add_argument("--stats", default=None, metavar="FILE", help="also write the stats JSON here")
    d.set_defaults(func=run_delay)
    s = sub.add_parser("sweep", help="delete chp-* namespaces and links of runs that were killed")
    s.set_defaults(func=run_sweep)


def _finite(value: float, flag: str) -> float:
    if not math.isfinite(value) or value < 0.0:
        raise CohapticError(f"{flag}: a finite number >= 0, got {value!r}")
    return value


def run_delay(args: argparse.Namespace) -> int:
    """``netpath delay``: validate, then serve until signalled."""
    from ..netpath.delayer import DelaySpec, serve

    if len(args.queue) != len(args.delay_ms):
        raise CohapticError(f"give one --delay-ms per --queue (got {len(args.queue)} queues, "
                            f"{len(args.delay_ms)} delays)")
    jitter_s = _finite(args.jitter_ms, "--jitter-ms") / 1e3
    specs = [DelaySpec(q, _finite(d, "--delay-ms") / 1e3, jitter_s, args.loss)
             for q, d in zip(args.queue, args.delay_ms)]
    return serve(specs, seed=args.seed, use_realtime=not args.no_realtime, stats_path=args.stats)


def run_sweep(args: argparse.Namespace) -> int:
    """``netpath sweep``: remove what dead runs left; print what went."""
    from ..netpath.namespaces import sweep

    gone = sweep()
    print(f"cohaptic netpath: swept {len(gone)} leftover(s)" + (f": {' '.join(gone)}" if gone else ""))
    return 0
