"""A link's datagrams through a packet mirror (``--via ID=udp://HOST:PORT``, Ch 7.1.5).

:class:`MirroredSocket` stands where a :class:`~.datagram.PeerSocket` would: its own
socket, connected to the mirror, sends each sealed datagram wrapped with the link's id
(:func:`cohaptic.mirror.wire.wrap_data`) and hands the peer's, unwrapped, to the link.
It registers the link with an authenticated hello at once and every second after
(:class:`cohaptic.mirror.client.Registration`), so a restarted mirror relearns the link
by itself; a mirror that has not answered for three seconds shows as ``mirror
unreachable`` in the link's ``udp`` status, while the link's control websocket stays
direct. The datagrams stay sealed end to end: the mirror sees the wrapping only.
"""

from __future__ import annotations

import asyncio
import socket
import time
from dataclasses import dataclass
from typing import Any, Callable

from ..mirror.client import REGISTER_EVERY_S, Registration
from ..mirror.wire import KIND_SITE, link_id_for, unwrap_data, wrap_data

__all__ = ["MirrorVia", "MirroredSocket"]

READS_PER_WAKE = 64
MAX_DATAGRAM = 2048


@dataclass(frozen=True)
class MirrorVia:
    """Where a link's datagrams go instead of the peer: the mirror, and its token."""

    host: str
    port: int
    token: str

    @property
    def url(self) -> str:
        return f"udp://{self.host}:{self.port}"


class MirroredSocket:
    """One link's datagram path through a mirror (the :class:`PeerSocket` interface)."""

    def __init__(self, via: MirrorVia, *, site_id: int, peer_id: int, session_name: str,
                 on_datagram: Callable[[bytes, float], None]) -> None:
        self.via = via
        self.link_id = link_id_for(site_id, peer_id, session_name)
        self.reg = Registration(via.token, KIND_SITE, site_id, self.link_id)
        self.on_datagram = on_datagram
        self.tx = self.tx_dropped = self.rx = self.rx_foreign = 0
        infos = socket.getaddrinfo(via.host, via.port, type=socket.SOCK_DGRAM)
        family, _, _, _, addr = infos[0]
        s = socket.socket(family, socket.SOCK_DGRAM)
        try:
            s.setblocking(False)
            s.connect(addr)
        except OSError:
            s.close()
            raise
        self.sock: socket.socket | None = s
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(s.fileno(), self._readable)
        self._hello_timer: asyncio.TimerHandle | None = None
        self._register()

    def _register(self) -> None:
        if self.sock is None:
            return
        self._raw_send(self.reg.hello(time.monotonic()))
        self._hello_timer = self._loop.call_later(REGISTER_EVERY_S, self._register)

    def _raw_send(self, data: bytes) -> bool:
        s = self.sock
        if s is None:
            return False
        try:
            s.send(data)
        except OSError:                # full buffer, or the mirror's port said unreachable
            self.tx_dropped += 1
            return False
        return True

    def send(self, data: bytes) -> bool:
        """Send one sealed datagram to the peer through the mirror."""
        if not self._raw_send(wrap_data(self.link_id, data)):
            return False
        self.tx += 1
        return True

    def _readable(self) -> None:
        s = self.sock
        if s is None:
            return
        now = time.monotonic()
        for _ in range(READS_PER_WAKE):
            try:
                data = s.recv(MAX_DATAGRAM)
            except BlockingIOError:
                return
            except OSError:             # ICMP: nobody at the mirror's port
                continue
            wrapped = unwrap_data(data)
            if wrapped is not None and wrapped[0] == self.link_id:
                self.rx += 1
                self.on_datagram(wrapped[1], now)
            elif not self.reg.on_ack(data, now):
                self.rx_foreign += 1

    def state(self, now_s: float | None = None) -> str:
        """``registered`` or ``mirror unreachable`` (no ACK for three seconds)."""
        now = time.monotonic() if now_s is None else now_s
        return "registered" if self.reg.reachable(now) else "mirror unreachable"

    def close(self) -> None:
        """Stop registering and reading; close the socket (idempotent)."""
        if self._hello_timer is not None:
            self._hello_timer.cancel()
        s, self.sock = self.sock, None
        if s is not None:
            try:
                self._loop.remove_reader(s.fileno())
            except (ValueError, RuntimeError):
                pass
            s.close()

    def stats(self) -> dict[str, Any]:
        """The link's ``udp`` status: through which mirror, whether it answers, counters."""
        return {"via": self.via.url, "mirror": self.state(), "link_id": self.link_id,
                "tx": self.tx, "tx_dropped": self.tx_dropped, "rx": self.rx,
                "rx_foreign": self.rx_foreign, "hellos": self.reg.hellos, "acks": self.reg.acks}
