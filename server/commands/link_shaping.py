"""Who delays a site's peer links, from its command line: the site itself
(``--emulate-links``, optionally each link's round trip, jitter and loss given with
``--link-rtt``/``--link-jitter-s``/``--link-loss``), the kernel (``--netem-links``: netem
already delays the packets, as the compose entrypoint arranges; ``--kernel-links``: a
``cohaptic netpath`` delayer does), or nobody.

The per-link flags let the compose entrypoint fall back to application-level emulation
with the very delays it would have given netem (half the round trip each way, the
channel model of Ch 2 and 9.2); they are validated here so a typo is one clear line.
"""

from __future__ import annotations

import argparse
import math
from typing import Any

from ..engine.errors import CohapticError
from .peer_args import parse_peer_items

__all__ = ["add_arguments", "parse_link_rtts", "link_shaping"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The link-shaping flags of ``cohaptic site`` (besides ``--emulate-links``)."""
    p.add_argument("--link-rtt", action="append", default=[], metavar="ID=SECONDS",
                   help="with --emulate-links: the round trip of the link to peer ID, half "
                        "each way, instead of the session's (repeat per peer)")
    p.add_argument("--link-jitter-s", type=float, default=None, metavar="S",
                   help="with --emulate-links: jitter (normal, std dev) of every emulated "
                        "one-way delay, s, instead of the session's")
    p.add_argument("--link-loss", type=float, default=None, metavar="P",
                   help="with --emulate-links: loss probability (0..1) of every emulated "
                        "link direction, instead of the session's")
    p.add_argument("--netem-links", action="store_true",
                   help="the kernel (netem) already delays the peer links; shown as "
                        "emulation 'netem' in /api/peers (set by docker/netem-entrypoint.sh)")
    p.add_argument("--kernel-links", action="store_true",
                   help="a kernel-path delayer (cohaptic netpath delay, NFQUEUE) already "
                        "delays the peer links; shown as emulation 'kernel' in /api/peers")


def _seconds(text: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise CohapticError(f"{what}: {text!r} is not a number of seconds") from None
    if not math.isfinite(v) or v < 0.0:
        raise CohapticError(f"{what}: must be a finite number of seconds >= 0, got {text!r}")
    return v


def parse_link_rtts(items: list[str], session: Any, site_id: int) -> dict[int, float]:
    """``--link-rtt ID=SECONDS`` items -> {peer id: round trip, s}; each a session peer,
    each once."""
    return parse_peer_items(items, session, site_id, flag="--link-rtt", form="ID=SECONDS",
                            convert=lambda value, item: _seconds(value, f"--link-rtt {item!r}"))


def link_shaping(args: argparse.Namespace, session: Any,
                 site_id: int) -> tuple[dict[int, tuple[Any, Any]], str | None]:
    """(per-peer (outgoing, incoming) impairments overriding the session's, who else
    shapes the links) for the bridge; a clear error for any inconsistent flag."""
    overrides = bool(args.link_rtt) or args.link_jitter_s is not None or args.link_loss is not None
    kernel_links = getattr(args, "kernel_links", False)
    if sum(map(bool, (args.netem_links, kernel_links, args.emulate_links))) > 1:
        raise CohapticError("--netem-links, --kernel-links and --emulate-links exclude each "
                            "other: either the kernel or the site delays the links, not both")
    if overrides and not args.emulate_links:
        raise CohapticError("--link-rtt/--link-jitter-s/--link-loss need --emulate-links "
                            "(they set the application-level link emulation)")
    if overrides and args.link_profile is not None:
        raise CohapticError("--link-rtt/--link-jitter-s/--link-loss and --link-profile "
                            "exclude each other")
    shaped_by = "netem" if args.netem_links else ("kernel" if kernel_links else None)
    if not overrides:
        return {}, shaped_by
    from ..bridge.emulation import LinkImpairment, impairment_for

    rtts = parse_link_rtts(args.link_rtt, session, site_id)
    jitter = (None if args.link_jitter_s is None
              else _seconds(str(args.link_jitter_s), "--link-jitter-s"))
    loss = args.link_loss
    if loss is not None and not (math.isfinite(loss) and 0.0 <= loss < 1.0):
        raise CohapticError(f"--link-loss: a probability in [0, 1), got {loss!r}")

    def direction(sender: int, receiver: int, peer: int) -> LinkImpairment:
        base = impairment_for(session, sender, receiver)
        return LinkImpairment(
            rtts[peer] / 2.0 if peer in rtts else base.one_way_delay_s,
            base.jitter_s if jitter is None else jitter,
            base.loss if loss is None else loss,
            base.loss_model, base.mean_burst_packets, base.duplicate)

    return {peer: (direction(site_id, peer, peer), direction(peer, site_id, peer))
            for peer in session.peers(site_id)}, shaped_by
