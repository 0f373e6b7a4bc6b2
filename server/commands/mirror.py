"""``cohaptic mirror``: the packet mirror (thesis Ch 7.1.5): forwards the datagrams of
registered links between their two sites, echoes probes, and can stand in for a far host
(``--delay-ms/--jitter-ms/--loss`` on each leg)."""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import os
import signal
import sys
from typing import Any

from ..engine.errors import CohapticError

__all__ = ["register", "parse_listen"]

MIRROR_NICE = -5


def register(subparsers: Any) -> None:
    """Add the ``mirror`` subcommand."""
    p = subparsers.add_parser(
        "mirror", help="the packet mirror: site -> mirror -> peer site for registered links",
        description="Forward the peer datagrams of links whose sites registered with an "
                    "authenticated hello (HMAC under the mirror token); echo probes "
                    "(cohaptic probe). Unregistered sources get nothing back.")
    p.add_argument("--listen", required=True, metavar="HOST:PORT", help="the UDP address")
    p.add_argument("--token-file", required=True, metavar="F",
                   help="file whose first line is the mirror token (sites and probes use it)")
    p.add_argument("--status-port", type=int, default=None, metavar="P",
                   help="serve the JSON status (GET /) on this TCP port")
    p.add_argument("--status-host", default="127.0.0.1", metavar="H")
    p.add_argument("--delay-ms", type=float, default=0.0, metavar="D",
                   help="stand in for a far host: delay each leg (site -> mirror, mirror -> "
                        "site) by D ms, so 45 gives 180 ms between two sites")
    p.add_argument("--jitter-ms", type=float, default=0.0, metavar="J",
                   help="normal jitter (std dev, ms) of each leg's delay")
    p.add_argument("--loss", type=float, default=0.0, metavar="P",
                   help="loss probability (0..1) of each leg")
    p.add_argument("--source-rate-hz", type=float, default=1000.0, metavar="R",
                   help="datagrams a second one source address may send (default 1000: "
                        "eight links at 125 Hz); beyond, dropped and counted as rate")
    p.add_argument("--log-interval-s", type=float, default=10.0, metavar="S",
                   help="one log line per link every S seconds")
    p.add_argument("--seed", type=int, default=None, help="seed of the far-host emulation")
    p.add_argument("--nice", type=int, default=MIRROR_NICE, metavar="N",
                   help=f"the mirror's nice value (default {MIRROR_NICE}, the sites' bridges' "
                        "rung: a mirror standing in for the network must not wait behind them; "
                        "refused without CAP_SYS_NICE, then it runs at its nice)")
    p.set_defaults(func=run)


def parse_listen(text: str, flag: str = "--listen") -> tuple[str, int]:
    """``HOST:PORT`` → (host, port), else one line naming the value."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise CohapticError(f"{flag} {text!r}: expected HOST:PORT with a port in 0..65535")
    return host, int(port)


def _far_host(args: argparse.Namespace) -> Any:
    from ..mirror.server import FarHost

    for flag, v, top in (("--delay-ms", args.delay_ms, 10_000.0),
                         ("--jitter-ms", args.jitter_ms, 10_000.0)):
        if not (math.isfinite(v) and 0.0 <= v < top):
            raise CohapticError(f"{flag}: a number of ms in [0, {top:.0f}), got {v!r}")
    if not (math.isfinite(args.loss) and 0.0 <= args.loss < 1.0):
        raise CohapticError(f"--loss: a probability in [0, 1), got {args.loss!r}")
    if not (math.isfinite(args.log_interval_s) and args.log_interval_s > 0):
        raise CohapticError(f"--log-interval-s: must be > 0, got {args.log_interval_s!r}")
    return FarHost(args.delay_ms / 1e3, args.jitter_ms / 1e3, args.loss)


def run(args: argparse.Namespace) -> int:
    from ..mirror.server import MirrorServer
    from ..security.tokens import load_token

    host, port = parse_listen(args.listen)
    if args.status_port is not None and not 0 <= args.status_port < 65536:
        raise CohapticError(f"--status-port {args.status_port}: a port in 0..65535")
    far_host = _far_host(args)
    token, _ = load_token(args.token_file)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s",
                        stream=sys.stdout)
    if not -20 <= args.nice <= 19:
        raise CohapticError(f"--nice: in -20..19, got {args.nice}")
    try:
        os.setpriority(os.PRIO_PROCESS, 0, args.nice)
    except OSError:
        logging.getLogger("cohaptic.mirror").info("nice %d refused; running at nice %d",
                                                  args.nice, os.getpriority(os.PRIO_PROCESS, 0))
    if not (math.isfinite(args.source_rate_hz) and args.source_rate_hz >= 1.0):
        raise CohapticError(f"--source-rate-hz: must be >= 1, got {args.source_rate_hz!r}")
    mirror = MirrorServer(token, far_host=far_host, seed=args.seed,
                          log_interval_s=args.log_interval_s,
                          source_rate_per_s=args.source_rate_hz)

    async def main() -> None:
        try:
            await mirror.start(host, port, args.status_port, args.status_host)
        except OSError as exc:
            raise CohapticError(f"--listen {args.listen}: {exc.strerror or exc}") from None
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        assert mirror.address is not None
        print(f"cohaptic mirror on udp://{mirror.address[0]}:{mirror.address[1]}"
              + (f", status http://{mirror.status_address[0]}:{mirror.status_address[1]}/"
                 if mirror.status_address else "")
              + (f", far host {far_host.delay_s * 1e3:g} ms +- {far_host.jitter_s * 1e3:g} ms "
                 f"loss {far_host.loss:g} per leg" if far_host.delay_s or far_host.jitter_s
                 or far_host.loss else ""), flush=True)
        try:
            await stop.wait()
        finally:
            mirror.log_links()
            await mirror.stop()

    asyncio.run(main())
    return 0
