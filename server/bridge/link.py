"""The bridge's state of one peer link, across its successive connections.

A :class:`Link` holds the socket in use (if any), its send queue and link emulator, the
statistics of the current connection, its horizon controller and the counters the status
tables report; :class:`GarbageMeter` decides when a peer sending bad frames is closed.
"""

from __future__ import annotations

import asyncio
import math
from collections import Counter

from .emulation import LinkEmulator, LinkImpairment
from .horizon import HorizonController
from .link_stats import LinkStats
from .sockets import Socket
from .udp_link import UdpLink

__all__ = ["GARBAGE_LIMIT", "GARBAGE_LEAK_PER_S", "GarbageMeter", "Link"]

GARBAGE_LIMIT, GARBAGE_LEAK_PER_S = 10.0, 1.0


class GarbageMeter:
    """Leaky bucket of bad frames: +1 per bad frame, leaking ``leak_per_s``; a peer whose
    level exceeds ``limit`` keeps sending garbage and is disconnected."""

    __slots__ = ("limit", "leak_per_s", "level", "_t")

    def __init__(self, limit: float = GARBAGE_LIMIT, leak_per_s: float = GARBAGE_LEAK_PER_S):
        self.limit, self.leak_per_s = limit, leak_per_s
        self.level, self._t = 0.0, -math.inf

    def bad(self, now_s: float) -> bool:
        """Count one bad frame at ``now_s``; True when the peer should be disconnected."""
        if math.isfinite(self._t):
            self.level = max(0.0, self.level - self.leak_per_s * (now_s - self._t))
        self._t = now_s
        self.level += 1.0
        return self.level > self.limit


class Link:
    """Everything the bridge knows about one peer, across its successive connections."""

    def __init__(self, peer_id: int, url: str | None, outgoing: LinkImpairment | None,
                 emulated_rtt_s: float | None) -> None:
        self.peer_id = peer_id
        self.url = url                          # set on the dialing side only
        self.outgoing = outgoing                # emulated impairment of frames we send
        self.emulated_rtt_s = emulated_rtt_s
        self.sock: Socket | None = None
        self.stats = LinkStats()
        self.emulator: LinkEmulator | None = None
        self.queue: asyncio.Queue[bytes | str] | None = None
        self.seq = 0
        self.echo_send_s = -1.0
        self.echo_arrival_s = 0.0
        self.connected_since_s = math.nan
        self.horizon = HorizonController()
        self.garbage = GarbageMeter()
        self.close_request: tuple[int, str] | None = None
        self.connects = 0
        self.last_error: str | None = None
        self.rejected: Counter[str] = Counter()
        self.tx_frames = self.tx_unconnected = self.tx_queue_full = 0
        self.peer_epoch: int | None = None      # the peer instance's id from the handshake
        self.epoch_changes = 0
        self.udp: UdpLink | None = None          # this connection's datagram path, if any
        self.ws_reason = "not connected"         # why the websocket carries packets without one
        self.tx_udp_failed = 0                   # frames the datagram socket did not take

    @property
    def connected(self) -> bool:
        """True while a socket is attached."""
        return self.sock is not None

    @property
    def horizon_s(self) -> float | None:
        """The measured horizon last posted, or ``None`` (the configured delay is in use)."""
        return self.horizon.horizon_s

    def enqueue(self, item: bytes | str) -> None:
        """Queue one frame for the writer; counted and dropped when unconnected or full."""
        q = self.queue
        if q is None:
            self.tx_unconnected += 1
            return
        try:
            q.put_nowait(item)
        except asyncio.QueueFull:
            self.tx_queue_full += 1
