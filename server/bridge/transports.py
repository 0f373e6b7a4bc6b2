"""The site's datagram side as the bridge sees it: the offer, the refusal, the path.

:class:`Transports` owns the site's UDP port (:class:`~.datagram.DatagramEndpoint`) and
its ``--transport`` mode. In a handshake it writes this side's offer (a fresh nonce per
connection), reads the other's (a malformed one refuses the link as ``malformed``, an
impossible pairing as ``transport``), and once both offered, derives the connection's
keys from the link secret and both nonces and opens a socket connected to the peer
(:class:`~.udp_link.UdpLink`). Under ``ws`` it holds no port and offers nothing.
"""

from __future__ import annotations

import asyncio
import logging
import socket
from types import MappingProxyType
from typing import Any, Callable, Mapping

from .datagram import DatagramEndpoint, DatagramError
from .handshake import Refusal
from .link_keys import derive_link_keys, new_nonce
from .mirror_path import MirroredSocket, MirrorVia
from .transport_choice import OfferError, UdpOffer, offer_doc, parse_offer, transport_refusal
from .udp_link import UdpLink, peer_budget_per_s

__all__ = ["Transports"]

log = logging.getLogger("cohaptic.bridge")


class Transports:
    """This site's transport mode and, unless ``ws``, its datagram port."""

    def __init__(self, site_id: int, mode: str, host: str, port: int,
                 count: Callable[[str, int], None], *, announce_port: int | None = None) -> None:
        self.site_id = site_id
        self.mode = mode
        self.endpoint: DatagramEndpoint | None = (
            DatagramEndpoint(host, port, count) if mode != "ws" else None)   # DatagramError
        self.announce_port = announce_port       # what peers are told, if not the bound port

    @property
    def port(self) -> int | None:
        """The UDP port this site reads (None under ``ws``)."""
        return self.endpoint.port if self.endpoint is not None else None

    @property
    def announced_port(self) -> int | None:
        """The UDP port peers are told to send to (None under ``ws``)."""
        if self.endpoint is None:
            return None
        return self.announce_port if self.announce_port is not None else self.endpoint.port

    def start(self) -> None:
        """Read the port on the running event loop."""
        if self.endpoint is not None:
            self.endpoint.start()

    def close(self) -> None:
        """Close the port and every peer socket on it."""
        if self.endpoint is not None:
            self.endpoint.close()

    # ------------------------------------------------------------------ handshake
    def offer(self) -> tuple[dict[str, Any] | None, bytes | None]:
        """The ``extra`` fields of a hello or accept, and the fresh nonce in them."""
        if self.endpoint is None:
            return None, None
        nonce = new_nonce()
        port = self.announced_port
        assert port is not None
        return {"udp": offer_doc(UdpOffer(port, nonce, self.mode))}, nonce

    def their_offer(self, msg: dict[str, Any], peer_id: int) -> UdpOffer | None:
        """The peer's offer when both sides will use datagrams (None: the websocket
        alone); raises :class:`Refusal` (``malformed``, ``transport``)."""
        try:
            theirs = parse_offer(msg)
        except OfferError as exc:
            raise Refusal("malformed", str(exc)) from None
        why = transport_refusal(self.mode, theirs, peer_id)
        if why is not None:
            raise Refusal("transport", why)
        return theirs if self.endpoint is not None else None

    def path(self, peer_id: int, *, secret: bytes, dialer: int, acceptor: int,
             my_nonce: bytes, theirs: UdpOffer, peer_addr: tuple[Any, ...],
             packet_period_s: float) -> UdpLink:
        """The connection's datagram path (keys derived, socket not yet open)."""
        mine_is_dialer = self.site_id == dialer
        keys = derive_link_keys(secret, dialer=dialer, acceptor=acceptor,
                                dialer_nonce=my_nonce if mine_is_dialer else theirs.nonce,
                                acceptor_nonce=theirs.nonce if mine_is_dialer else my_nonce,
                                me=self.site_id)
        return UdpLink(keys, site_id=self.site_id, peer_id=peer_id, mode=self.mode,
                       peer_addr=peer_addr, rate_per_s=peer_budget_per_s(packet_period_s))

    async def resolve(self, host: str, port: int) -> tuple[Any, ...] | None:
        """The peer's datagram address (its URL's host, the port it announced), in this
        port's family; None (logged) if it cannot be resolved."""
        assert self.endpoint is not None
        try:
            infos = await asyncio.get_running_loop().getaddrinfo(
                host, port, family=self.endpoint.family, type=socket.SOCK_DGRAM)
        except OSError as exc:
            log.warning("site %d: datagrams to %s:%d: %s", self.site_id, host, port, exc)
            return None
        return infos[0][4] if infos else None

    # links whose datagrams go through a packet mirror (``--via``): see :meth:`set_vias`
    vias: Mapping[int, MirrorVia] = MappingProxyType({})
    session_name: str = ""

    def set_vias(self, vias: Mapping[int, MirrorVia], session_name: str) -> None:
        """Send the datagrams of the links to these peers through their mirrors (the
        link id both sites derive names the session)."""
        self.vias, self.session_name = dict(vias), session_name

    def open(self, ul: UdpLink, on_datagram: Callable[[bytes, float], None]) -> str | None:
        """Open ``ul``'s socket (through its mirror under ``--via``); None, or why it
        could not be opened."""
        assert self.endpoint is not None
        via = self.vias.get(ul.peer_id)
        try:
            if via is not None:
                ul.sock = MirroredSocket(via, site_id=self.site_id, peer_id=ul.peer_id,  # type: ignore[assignment]
                                         session_name=self.session_name, on_datagram=on_datagram)
                return None
            ul.sock = self.endpoint.open_peer(ul.peer_addr, on_datagram)
        except DatagramError as exc:
            log.warning("site %d: %s", self.site_id, exc.strerror)
            ul.choice.has_path = False
            return exc.strerror
        except OSError as exc:          # the mirror's address cannot be used
            log.warning("site %d: datagrams via %s: %s", self.site_id, via.url if via else "?",
                        exc.strerror or exc)
            ul.choice.has_path = False
            return f"mirror unreachable: {exc.strerror or exc}"
        return None
