"""One connection's datagram path: its keys, counters, replay window, budget and socket.

The bridge makes a :class:`UdpLink` when both ends offered datagrams in the handshake,
seals each frame it sends over it (:meth:`UdpLink.seal_frame`), probes at
:data:`~.transport_choice.PROBE_PERIOD_S` while nothing else went out, and hands each
datagram read to :meth:`UdpLink.receive`, which answers with the plaintext or the
reason it was dropped: ``udp_size`` (not a datagram of ours), ``udp_auth`` (not sealed
by the peer's key of this connection, or another kind or sender), ``udp_replay`` (a
counter already taken or too old) or ``udp_rate`` (the peer over its budget). None of
these counts toward closing the link: anyone can send them with the peer's address.
"""

from __future__ import annotations

import math
from typing import Any

from .datagram import (FLAG_HEARS, FRAME_DATAGRAM_SIZE, HEADER, KIND_FRAME, KIND_PROBE, PROBE,
                       PROBE_DATAGRAM_SIZE, PeerSocket, TokenBucket, decode_header, encode_header)
from .link_keys import InvalidTag, LinkKeys, ReplayWindow
from .transport_choice import PROBE_PERIOD_S, TransportChoice

__all__ = ["UdpLink", "peer_budget_per_s", "BURST_DATAGRAMS"]

BURST_DATAGRAMS = 250.0        # a peer's emulator may release a second's frames at once


def peer_budget_per_s(packet_period_s: float) -> float:
    """Datagrams a second an authenticated peer may send: four times its packet rate
    plus the probes, at least 200."""
    return max(200.0, 4.0 / packet_period_s + 2.0 / PROBE_PERIOD_S)


class UdpLink:
    """The datagram side of one connection to ``peer_id`` (see the module docstring)."""

    def __init__(self, keys: LinkKeys, *, site_id: int, peer_id: int, mode: str,
                 peer_addr: tuple[Any, ...], rate_per_s: float) -> None:
        self.keys = keys
        self.site_id, self.peer_id = site_id, peer_id
        self.peer_addr = peer_addr
        self.choice = TransportChoice(mode, peer_id, has_path=True)
        self.window = ReplayWindow()
        self.bucket = TokenBucket(rate_per_s, BURST_DATAGRAMS)
        self.counter = 0                    # of datagrams sealed (the AEAD nonce)
        self.sock: PeerSocket | None = None
        self.last_tx_s = -math.inf
        self.frames_tx = self.probes_tx = self.frames_rx = self.probes_rx = 0

    # ------------------------------------------------------------------ sending
    def flags(self, now_s: float) -> int:
        """The flags this side's frames and probes carry (``FLAG_HEARS``)."""
        return FLAG_HEARS if self.choice.hearing(now_s) else 0

    def _seal(self, kind: int, plaintext: bytes) -> bytes:
        self.counter += 1
        header = encode_header(kind, self.site_id, self.counter)
        return header + self.keys.seal(self.counter, plaintext, header)

    def seal_frame(self, frame: bytes) -> bytes:
        """The datagram carrying one packet frame."""
        return self._seal(KIND_FRAME, frame)

    def send_frame(self, frame: bytes, now_s: float) -> bool:
        """Seal and send one frame; False if it was not sent (counted by the socket)."""
        if self.sock is None or not self.sock.send(self.seal_frame(frame)):
            return False
        self.last_tx_s = now_s
        self.frames_tx += 1
        return True

    def probe_due(self, now_s: float) -> bool:
        """True when nothing went out over datagrams for a probe period."""
        return self.sock is not None and now_s - self.last_tx_s >= PROBE_PERIOD_S

    def send_probe(self, now_s: float) -> None:
        """A probe: the path is alive, and whether this side hears the peer."""
        if self.sock is not None and self.sock.send(self._seal(KIND_PROBE,
                                                               PROBE.pack(self.flags(now_s)))):
            self.last_tx_s = now_s
            self.probes_tx += 1

    # ------------------------------------------------------------------ receiving
    def receive(self, data: bytes, now_s: float) -> tuple[str, bytes | int]:
        """``("frame", frame bytes)``, ``("probe", flags)`` or ``("reject", reason)``."""
        if len(data) not in (FRAME_DATAGRAM_SIZE, PROBE_DATAGRAM_SIZE):
            return "reject", "udp_size"
        head = decode_header(data)
        if head is None:
            return "reject", "udp_auth"
        kind, site, counter = head
        expected = FRAME_DATAGRAM_SIZE if kind == KIND_FRAME else PROBE_DATAGRAM_SIZE
        if site != self.peer_id or len(data) != expected:
            return "reject", "udp_auth"
        if not self.window.fresh(counter):
            return "reject", "udp_replay"
        try:
            plain = self.keys.open(counter, data[HEADER.size:], data[:HEADER.size])
        except InvalidTag:
            return "reject", "udp_auth"
        self.window.take(counter)
        if not self.bucket.take(now_s):
            return "reject", "udp_rate"
        self.choice.on_datagram(now_s)
        if kind == KIND_PROBE:
            (flags,) = PROBE.unpack(plain)
            self.choice.on_peer_flag(bool(flags & FLAG_HEARS))
            self.probes_rx += 1
            return "probe", flags
        self.frames_rx += 1
        return "frame", plain

    # ------------------------------------------------------------------ reads
    def stats(self) -> dict[str, Any]:
        """Counters for ``/api/metrics`` and ``/api/peers``."""
        host, port = self.peer_addr[0], self.peer_addr[1]
        out: dict[str, Any] = {"peer": f"{host}:{port}", "frames_tx": self.frames_tx,
                               "probes_tx": self.probes_tx, "frames_rx": self.frames_rx,
                               "probes_rx": self.probes_rx, "switches": self.choice.switches}
        if self.sock is not None:
            out.update(self.sock.stats())
        return out

    def close(self) -> None:
        """Close the socket (idempotent)."""
        if self.sock is not None:
            self.sock.close()
            self.sock = None
