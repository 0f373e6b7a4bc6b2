"""The mirror's UDP server: the forwarding table on a socket, far-host delay, status.

Every datagram is handed to :class:`~.table.ForwardingTable` with the time; what it
says to send is sent, after the emulated far host's delay when ``--delay-ms`` /
``--jitter-ms`` / ``--loss`` are given: each datagram crosses two legs (site → mirror,
mirror → site), each delayed ``delay + N(0, jitter)`` and lost with probability
``loss``, so ``--delay-ms 45`` is a 90 ms round trip to the mirror and 180 ms between
two sites, as in the thesis (Ch 7.1.5). Once a second idle links expire; every
``log_interval_s`` one log line per link; ``GET /`` on the status port is the JSON
status.
"""

from __future__ import annotations

import asyncio
import json
import logging
import random
import socket
import time
from dataclasses import dataclass
from typing import Any

from .table import ForwardingTable

__all__ = ["FarHost", "MirrorServer"]

log = logging.getLogger("cohaptic.mirror")

TICK_S = 1.0
RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024


@dataclass(frozen=True)
class FarHost:
    """What each leg to the mirror does to a datagram: delay, jitter (std dev), loss."""

    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0

    def __post_init__(self) -> None:
        if not (0.0 <= self.delay_s < 10.0 and 0.0 <= self.jitter_s < 10.0):
            raise ValueError("delay and jitter must be in [0, 10) s")
        if not 0.0 <= self.loss < 1.0:
            raise ValueError("loss must be a probability in [0, 1)")

    def two_legs_s(self, rng: random.Random) -> float | None:
        """The delay of one datagram over both legs, or None if a leg lost it."""
        total = 0.0
        for _ in range(2):
            if self.loss and rng.random() < self.loss:
                return None
            total += max(0.0, self.delay_s + (rng.gauss(0.0, self.jitter_s) if self.jitter_s else 0.0))
        return total


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, server: "MirrorServer") -> None:
        self.server = server

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.server.on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:       # ICMP unreachable from a peer
        self.server.send_errors += 1


class MirrorServer:
    """A running mirror on one UDP address (see the module docstring)."""

    def __init__(self, token: str, *, far_host: FarHost = FarHost(), seed: int | None = None,
                 log_interval_s: float = 10.0, **table_options: Any) -> None:
        self.table = ForwardingTable(token, **table_options)
        self.far_host = far_host
        self.rng = random.Random(seed)
        self.log_interval_s = log_interval_s
        self.emulated_loss = 0
        self.send_errors = 0
        self.transport: asyncio.DatagramTransport | None = None
        self._status_server: asyncio.AbstractServer | None = None
        self._tasks: list[asyncio.Task] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self.started_s = time.monotonic()
        self.address: tuple[str, int] | None = None
        self.status_address: tuple[str, int] | None = None

    async def start(self, host: str, port: int, status_port: int | None = None,
                    status_host: str = "127.0.0.1") -> None:
        """Bind the UDP socket (and the status port); start the upkeep task."""
        self._loop = asyncio.get_running_loop()
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
            sock.bind((host, port))
        except OSError:
            sock.close()
            raise
        sock.setblocking(False)
        self.transport, _ = await self._loop.create_datagram_endpoint(lambda: _Protocol(self),
                                                                      sock=sock)
        self.address = sock.getsockname()[:2]
        if status_port is not None:
            self._status_server = await asyncio.start_server(self._serve_status, status_host,
                                                             status_port)
            self.status_address = self._status_server.sockets[0].getsockname()[:2]
        self._tasks.append(asyncio.create_task(self._upkeep()))

    async def stop(self) -> None:
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        if self._status_server is not None:
            self._status_server.close()
            await self._status_server.wait_closed()
        if self.transport is not None:
            self.transport.close()

    def on_datagram(self, data: bytes, addr: Any) -> None:
        out = self.table.receive(data, addr[:2], time.monotonic(), time.time_ns())
        if out is None or self.transport is None:
            return
        destination, payload = out
        if not self.far_host.delay_s and not self.far_host.jitter_s and not self.far_host.loss:
            self.transport.sendto(payload, destination)
            return
        delay_s = self.far_host.two_legs_s(self.rng)
        if delay_s is None:
            self.emulated_loss += 1
            return
        assert self._loop is not None
        self._loop.call_later(delay_s, self._send, payload, destination)

    def _send(self, payload: bytes, destination: Any) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(payload, destination)

    def status(self) -> dict[str, Any]:
        """The table's status, the far host's settings and the mirror's own counters."""
        doc = self.table.status()
        doc.update({
            "listen": f"{self.address[0]}:{self.address[1]}" if self.address else None,
            "uptime_s": round(time.monotonic() - self.started_s, 1),
            "far_host": {"delay_ms": self.far_host.delay_s * 1e3,
                         "jitter_ms": self.far_host.jitter_s * 1e3, "loss": self.far_host.loss},
            "emulated_loss": self.emulated_loss, "send_errors": self.send_errors,
        })
        return doc

    async def _upkeep(self) -> None:
        next_log = time.monotonic() + self.log_interval_s
        while True:
            await asyncio.sleep(TICK_S)
            now = time.monotonic()
            for link_id in self.table.tick(now):
                log.info("link %08x: expired (no datagram for %.0f s)", link_id, self.table.idle_s)
            if now >= next_log:
                next_log = now + self.log_interval_s
                self.log_links()

    def log_links(self) -> None:
        """One line per link: its sites, forwarded, dropped and rate."""
        for row in self.table.status()["links"]:
            log.info("link %08x: %s %s forwarded %d dropped %d rate %.1f/s", row["link"],
                     row["kind"], "<->".join(map(str, row["sites"])), row["forwarded"],
                     row["dropped"], row["rate_per_s"])

    async def _serve_status(self, reader: asyncio.StreamReader,
                            writer: asyncio.StreamWriter) -> None:
        try:
            await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), timeout=5.0)
            body = json.dumps(self.status()).encode()
            writer.write(b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n"
                         b"Content-Length: " + str(len(body)).encode() +
                         b"\r\nConnection: close\r\n\r\n" + body)
            await writer.drain()
        except (asyncio.TimeoutError, asyncio.IncompleteReadError, asyncio.LimitOverrunError,
                ConnectionError):
            pass
        finally:
            writer.close()
