"""``cohaptic site --via ID=udp://HOST:PORT``: the datagrams of the link to peer ID go
through a packet mirror (``cohaptic mirror``) while its websocket control channel stays
direct; ``--mirror-token-file`` holds the mirror's token (not the session's: the mirror
needs to know only that a link may register, never the keys that seal its packets)."""

from __future__ import annotations

import argparse
from typing import Any

from ..engine.errors import CohapticError
from .peer_args import parse_peer_items

__all__ = ["add_arguments", "parse_vias", "attach"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``--via`` and ``--mirror-token-file``."""
    p.add_argument("--via", action="append", default=[], metavar="ID=udp://HOST:PORT",
                   help="send the datagrams of the link to peer ID through this packet mirror "
                        "(cohaptic mirror); the control websocket stays direct (repeat per peer)")
    p.add_argument("--mirror-token-file", default=None, metavar="F",
                   help="with --via: the file whose first line is the mirror's token")


def parse_vias(args: argparse.Namespace, session: Any, site_id: int,
               transport: str) -> dict[int, Any]:
    """{peer: MirrorVia} from ``--via`` items; one line for any inconsistent flag."""
    if not args.via:
        if args.mirror_token_file is not None:
            raise CohapticError("--mirror-token-file needs --via (which links go through it)")
        return {}
    if transport == "ws":
        raise CohapticError("--via needs datagrams (--transport udp or auto): the mirror "
                            "forwards datagrams, not the websocket")
    if args.mirror_token_file is None:
        raise CohapticError("--via needs --mirror-token-file (the mirror's token)")
    from ..bridge.mirror_path import MirrorVia
    from ..mirror.client import parse_udp_url
    from ..security.tokens import load_token

    token, _ = load_token(args.mirror_token_file)

    def convert(value: str, item: str) -> Any:
        try:
            host, port = parse_udp_url(value)
        except ValueError as exc:
            raise CohapticError(f"--via {item!r}: {exc}") from None
        return MirrorVia(host, port, token)

    return parse_peer_items(args.via, session, site_id, flag="--via",
                            form="ID=udp://HOST:PORT", convert=convert)


def attach(bridge: Any, vias: dict[int, Any], session: Any) -> None:
    """Point the bridge's datagram paths of those links at their mirrors."""
    if vias and bridge is not None:
        bridge.transports.set_vias(vias, session.name)
