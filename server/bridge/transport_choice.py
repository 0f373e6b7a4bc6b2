"""Which transport carries a link's peer packets: datagrams or the websocket (pure).

Each side offers datagrams in its hello or accept (``"udp": {"port", "nonce",
"transport"}``; a ``--transport ws`` site offers none). ``udp`` at either end with no
offer at the other refuses the link (``transport``): never silently on the websocket.
Under ``auto`` a sender uses datagrams while it hears the peer's datagrams (one in the
last :data:`FALLBACK_AFTER_S`) and the peer says, in the flags of its frames and probes,
that it hears ours; otherwise the websocket, which stays the link's control channel.
Each direction is chosen by its sender. Rules and reasons: ``docs/bridge.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from ..engine.session import TRANSPORTS
from .link_keys import NONCE_BYTES

__all__ = ["TRANSPORTS", "FALLBACK_AFTER_S", "PROBE_PERIOD_S", "UdpOffer", "OfferError", "parse_offer",
           "offer_doc", "transport_refusal", "TransportChoice", "parse_transport"]

FALLBACK_AFTER_S = 1.0        # auto: no datagram heard for this long → the websocket
PROBE_PERIOD_S = 0.1          # a datagram at least this often while a path exists


class OfferError(ValueError):
    """A hello/accept whose ``udp`` field is malformed (the text says which part)."""


def parse_transport(text: str, where: str) -> str:
    """``auto``, ``udp`` or ``ws``; anything else a one-line ``ValueError`` naming ``where``."""
    if text not in TRANSPORTS:
        raise ValueError(f"{where} {text!r}: choose one of {', '.join(TRANSPORTS)}")
    return text


@dataclass(frozen=True)
class UdpOffer:
    """A side's datagram offer: its port, its fresh nonce and the mode it runs."""

    port: int
    nonce: bytes
    transport: str


def offer_doc(offer: UdpOffer) -> dict[str, Any]:
    """The ``udp`` field of a hello or accept."""
    return {"port": offer.port, "nonce": offer.nonce.hex(), "transport": offer.transport}


def parse_offer(msg: dict[str, Any]) -> UdpOffer | None:
    """The ``udp`` field of a hello or accept (None: no datagrams offered); raises
    :class:`OfferError` when it is there but malformed."""
    doc = msg.get("udp")
    if doc is None:
        return None
    if not isinstance(doc, dict):
        raise OfferError("'udp' must be an object")
    port, nonce, mode = doc.get("port"), doc.get("nonce"), doc.get("transport")
    if isinstance(port, bool) or not isinstance(port, int) or not 0 < port < 65536:
        raise OfferError(f"'udp.port' must be a port number, got {str(port)[:20]!r}")
    if not isinstance(nonce, str) or len(nonce) != 2 * NONCE_BYTES:
        raise OfferError(f"'udp.nonce' must be {2 * NONCE_BYTES} hex digits")
    try:
        raw = bytes.fromhex(nonce)
    except ValueError:
        raise OfferError("'udp.nonce' is not hex") from None
    if mode not in ("auto", "udp"):
        raise OfferError(f"'udp.transport' must be auto or udp, got {str(mode)[:20]!r}")
    return UdpOffer(port, raw, mode)


def transport_refusal(mine: str, theirs: UdpOffer | None, peer_id: int) -> str | None:
    """Why this side (running ``mine``) must refuse a link whose other end offered
    ``theirs``, or None."""
    if mine == "udp" and theirs is None:
        return (f"this site requires datagrams (--transport udp) and site {peer_id} offers "
                f"none (it runs --transport ws)")
    if mine == "ws" and theirs is not None and theirs.transport == "udp":
        return (f"site {peer_id} requires datagrams (--transport udp) and this site runs "
                f"--transport ws")
    return None


class TransportChoice:
    """One connection's choice of transport for what this side sends (see the module
    docstring). Fed with datagram arrivals and the peer's "I hear you" flag; times are
    passed in (seconds, one monotonic clock)."""

    __slots__ = ("mode", "peer_id", "has_path", "heard_s", "peer_hears", "switches", "_last")

    def __init__(self, mode: str, peer_id: int, *, has_path: bool) -> None:
        self.mode = mode
        self.peer_id = peer_id
        self.has_path = has_path          # both offered datagrams and a socket is open
        self.heard_s = -math.inf          # last authenticated datagram from the peer
        self.peer_hears = False           # the peer's flag in its newest frame or probe
        self.switches = 0                 # udp <-> ws changes of this connection
        self._last = "ws"

    def on_datagram(self, now_s: float) -> None:
        """An authenticated datagram arrived from the peer."""
        self.heard_s = now_s

    def on_peer_flag(self, hears: bool) -> None:
        """The peer's newest frame or probe says whether it hears our datagrams."""
        self.peer_hears = hears

    def hearing(self, now_s: float) -> bool:
        """True while the peer's datagrams arrive (the flag this side sends)."""
        return now_s - self.heard_s <= FALLBACK_AFTER_S

    def current(self, now_s: float) -> str:
        """``udp`` or ``ws``: what carries the next packet."""
        if self.mode == "udp":
            return "udp"
        if not self.has_path:
            return "ws"
        return "udp" if self.hearing(now_s) and self.peer_hears else "ws"

    def observe(self, now_s: float) -> bool:
        """Note :meth:`current` (counted in ``switches``); True if it changed since the
        last observation."""
        now = self.current(now_s)
        if now == self._last:
            return False
        self._last = now
        self.switches += 1
        return True

    def reason(self, now_s: float) -> str:
        """Why :meth:`current` is what it is, for ``/api/peers``."""
        if self.mode == "udp":
            return "required (--transport udp)" + ("" if self.has_path else
                                                   ", but no datagram socket could be opened")
        if not self.has_path:
            if self.mode == "ws":
                return "this site runs --transport ws"
            return f"site {self.peer_id} offers no datagrams"
        hearing = self.hearing(now_s)
        if hearing and self.peer_hears:
            return "datagrams arrive both ways"
        if not hearing:
            if math.isinf(self.heard_s):
                return f"no datagram from site {self.peer_id} yet"
            return (f"no datagram from site {self.peer_id} for "
                    f"{now_s - self.heard_s:.1f} s")
        return f"site {self.peer_id} does not hear this site's datagrams"
