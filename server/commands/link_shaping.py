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

__all__ = ["add_arguments", "parse_link_rtts", "link_shaping", "link_profile_arg",
           "named_profile", "NAMED_PROFILES"]

# the bridge's named profiles (cohaptic.bridge.NETWORK_PROFILES, thesis Table 2.1), spelled
# out so that the CLI loads without importing the bridge
NAMED_PROFILES = ("bristol", "amsterdam", "north-carolina", "lan")


def _is_profile_file(text: str) -> bool:
    return text.endswith(".toml") or "/" in text


def link_profile_arg(text: str) -> str:
    """``--link-profile``'s argparse type: a named profile or a profile file
    (``cohaptic probe --out``), else argparse's one-line refusal."""
    if text in NAMED_PROFILES or _is_profile_file(text):
        return text
    raise argparse.ArgumentTypeError(f"invalid choice: {text!r} (choose from "
                                     f"{', '.join(NAMED_PROFILES)}, or a profile FILE.toml "
                                     "written by cohaptic probe)")


def named_profile(value: str | None) -> str | None:
    """The named profile the bridge applies itself (None for a profile file, whose
    impairments :func:`link_shaping` returns)."""
    return None if value is None or _is_profile_file(value) else value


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
    if args.link_profile is not None and named_profile(args.link_profile) is None:
        return _file_profile(args.link_profile, session, site_id), shaped_by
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


def _file_profile(path: str, session: Any,
                  site_id: int) -> dict[int, tuple[Any, Any]]:
    """Every link's two directions from a profile file: half its round trip each way,
    its jitter and its loss."""
    from ..bridge.emulation import LinkImpairment
    from ..netpath.profile import load_path_profile

    profile = load_path_profile(path)          # PathProfileError: one line naming the file
    one_way = LinkImpairment(profile.rtt_s / 2.0, profile.jitter_rms_s, profile.loss)
    return {peer: (one_way, one_way) for peer in session.peers(site_id)}


def add_profile_file_argument(p: argparse.ArgumentParser) -> None:
    """``--link-profile FILE`` for ``simulate`` and ``optimize``: a measured path's round trip
    (and, for the simulator, its jitter and loss) in place of ``--rtt-ms``."""
    p.add_argument("--link-profile", default=None, metavar="FILE.toml",
                   help="a measured path (cohaptic probe --out): its round trip on every link "
                        "(and its jitter and loss where the command models them); excludes --rtt-ms")


def take_profile_file(args: argparse.Namespace, *, channel: bool) -> None:
    """Fill ``args.rtt_ms`` (and with ``channel`` ``args.jitter_ms``/``args.loss`` where not
    given) from ``--link-profile FILE``; a clear error if both it and ``--rtt-ms`` are given."""
    if getattr(args, "link_profile", None) is None:
        return
    if args.rtt_ms is not None:
        raise CohapticError("--link-profile and --rtt-ms exclude each other (the profile "
                            "holds the round trip)")
    from ..netpath.profile import load_path_profile

    profile = load_path_profile(args.link_profile)
    args.rtt_ms = profile.rtt_s * 1e3
    if channel:
        if getattr(args, "jitter_ms", None) is None:
            args.jitter_ms = profile.jitter_rms_s * 1e3
        if getattr(args, "loss", None) is None and profile.loss > 0.0:
            args.loss = profile.loss
