"""A mirror's users: a link endpoint's registration, and the path probe.

:class:`Registration` is sans-I/O: it makes a fresh hello each time it is asked (every
:data:`REGISTER_EVERY_S`, so a restarted mirror relearns the link within a second) and
says whether the mirror answered lately (:meth:`Registration.reachable`: ``mirror
unreachable`` after :data:`UNREACHABLE_S` of silence). :func:`probe` registers as a probe
and measures the path through the mirror's echo (thesis Table 2.1's figures).
"""

from __future__ import annotations

import asyncio
import secrets
import socket
import time
from dataclasses import dataclass, field

from ..netpath.stats import PathStats, ProbeRecord, path_stats
from .wire import KIND_PROBE, Hello, check_ack, decode_echo, encode_echo, encode_hello

__all__ = ["Registration", "MirrorUnreachable", "probe", "REGISTER_EVERY_S", "UNREACHABLE_S",
           "parse_udp_url"]

REGISTER_EVERY_S = 1.0
UNREACHABLE_S = 3.0
FIRST_ANSWER_S = 3.0
ACK_PATIENCE_S = 10.0          # a late ACK still says the mirror is there


class MirrorUnreachable(Exception):
    """The mirror did not answer a hello (down, filtered, or a different token)."""


def parse_udp_url(text: str) -> tuple[str, int]:
    """``udp://HOST:PORT`` → (host, port); ValueError naming the problem."""
    if not text.startswith("udp://"):
        raise ValueError(f"{text!r}: expected udp://HOST:PORT")
    host, sep, port = text[len("udp://"):].rstrip("/").rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"{text!r}: expected udp://HOST:PORT with a port in 1..65535")
    return host, int(port)


@dataclass
class Registration:
    """One endpoint's hellos and the mirror's answers to them."""

    token: str
    kind: int
    site_id: int
    link_id: int
    last_ack_s: float | None = None
    acks: int = 0
    hellos: int = 0
    _pending: dict[bytes, float] = field(default_factory=dict)

    def hello(self, now_s: float, wall_ns: int | None = None) -> bytes:
        """A fresh hello (new nonce, the wall clock's time)."""
        nonce = secrets.token_bytes(16)
        self._pending = {n: t for n, t in self._pending.items() if now_s - t < ACK_PATIENCE_S}
        self._pending[nonce[:8]] = now_s
        self.hellos += 1
        return encode_hello(self.token, Hello(self.kind, self.site_id, self.link_id,
                                              time.time_ns() if wall_ns is None else wall_ns,
                                              nonce))

    def on_ack(self, data: bytes, now_s: float) -> bool:
        """Take an ACK if it is an authentic answer to one of our recent hellos."""
        nonce8 = check_ack(self.token, data, self.link_id)
        if nonce8 is None or self._pending.pop(nonce8, None) is None:
            return False
        self.last_ack_s = now_s
        self.acks += 1
        return True

    def reachable(self, now_s: float) -> bool:
        """The mirror answered within :data:`UNREACHABLE_S`."""
        return self.last_ack_s is not None and now_s - self.last_ack_s <= UNREACHABLE_S


class _ProbeProtocol(asyncio.DatagramProtocol):
    def __init__(self, reg: Registration) -> None:
        self.reg = reg
        self.records: list[ProbeRecord] = []
        self.acked = asyncio.Event()

    def datagram_received(self, data: bytes, addr: object) -> None:
        now = time.monotonic()
        echo = decode_echo(data)
        if echo is not None and echo[0] == self.reg.link_id:
            self.records.append(ProbeRecord(echo[1], echo[2] / 1e9, now))
        elif self.reg.on_ack(data, now):
            self.acked.set()

    def error_received(self, exc: Exception) -> None:
        pass


async def probe(host: str, port: int, token: str, *, rate_hz: float = 125.0,
                seconds: float = 30.0) -> PathStats:
    """Probe the path to a mirror: ``rate_hz`` echo packets for ``seconds``; raises
    :class:`MirrorUnreachable` if no hello is answered within :data:`FIRST_ANSWER_S`."""
    loop = asyncio.get_running_loop()
    infos = await loop.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    if not infos:
        raise MirrorUnreachable(f"udp://{host}:{port}: no address")
    reg = Registration(token, KIND_PROBE, 0, secrets.randbits(32))
    transport, proto = await loop.create_datagram_endpoint(lambda: _ProbeProtocol(reg),
                                                           remote_addr=infos[0][4][:2])
    try:
        deadline = time.monotonic() + FIRST_ANSWER_S
        while not proto.acked.is_set():
            transport.sendto(reg.hello(time.monotonic()))
            try:
                await asyncio.wait_for(proto.acked.wait(), timeout=min(0.5, max(
                    0.01, deadline - time.monotonic())))
            except asyncio.TimeoutError:
                if time.monotonic() >= deadline:
                    raise MirrorUnreachable(f"udp://{host}:{port}: no answer to a hello within "
                                            f"{FIRST_ANSWER_S:.0f} s (mirror down, filtered, "
                                            "or another token)") from None
        period_s = 1.0 / rate_hz
        count = max(1, round(seconds * rate_hz))
        start = time.monotonic()
        next_hello = start + REGISTER_EVERY_S
        for seq in range(count):
            due = start + seq * period_s
            delay = due - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            now = time.monotonic()
            if now >= next_hello:
                transport.sendto(reg.hello(now))
                next_hello = now + REGISTER_EVERY_S
            transport.sendto(encode_echo(reg.link_id, seq, time.monotonic_ns()))
        slowest = max((r.received_s - r.sent_s for r in proto.records), default=0.0)
        await asyncio.sleep(min(5.0, max(0.5, 3.0 * slowest)))
        return path_stats(count, list(proto.records))
    finally:
        transport.close()
