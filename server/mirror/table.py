"""The mirror's forwarding table: link id → its two registered endpoints, and the counters.

Pure (no sockets, no clock of its own): the server passes each datagram with its
source address and the time, and is told where to send what. A datagram is forwarded
only from an endpoint that registered with a valid hello for that link and only to the
link's other endpoint; a probe's echo goes back to the probe itself, the same size.
Everything else is dropped and counted under one reason of :data:`DROP_REASONS`.
Counters are plain integers: they never saturate.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Hashable

from .wire import KIND_PROBE, MAGIC_HELLO, decode_echo, decode_hello, encode_ack, unwrap_data, \
    verify_hello

__all__ = ["ForwardingTable", "DROP_REASONS", "Endpoint", "LinkEntry", "TokenBucket"]

Address = Hashable

DROP_REASONS = ("unregistered", "hello_auth", "hello_replay", "no_peer", "rate", "link_full")
IDLE_S = 10.0                  # an endpoint silent this long is forgotten
MAX_SKEW_S = 30.0              # a hello's timestamp may be this far from the mirror's clock
SOURCE_RATE_PER_S = 1000.0     # datagrams per second per source address (8 links at 125 Hz)
SOURCE_BURST = 200.0
HELLO_RATE_PER_S = 20.0        # hellos per second per source (each costs an HMAC)
MAX_SOURCES = 10_000           # rate buckets kept; beyond, new sources are refused as "rate"
RATE_WINDOW_S = 5.0


class TokenBucket:
    """``rate`` tokens per second up to ``burst``; :meth:`take` spends one if there is one."""

    __slots__ = ("rate", "burst", "tokens", "stamp_s")

    def __init__(self, rate: float, burst: float, now_s: float) -> None:
        self.rate, self.burst, self.tokens, self.stamp_s = rate, burst, burst, now_s

    def take(self, now_s: float) -> bool:
        self.tokens = min(self.burst, self.tokens + (now_s - self.stamp_s) * self.rate)
        self.stamp_s = now_s
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


@dataclass
class Endpoint:
    """One registered end of a link."""

    site_id: int
    kind: int
    address: Address
    last_seen_s: float
    last_hello_ns: int


@dataclass
class LinkEntry:
    """A link's endpoints (at most two sites, or one probe) and its own counters."""

    link_id: int
    endpoints: dict[int, Endpoint] = field(default_factory=dict)
    forwarded: int = 0
    dropped: int = 0
    rate_samples: deque = field(default_factory=lambda: deque(maxlen=64))

    def rate_per_s(self) -> float:
        """Forwarded datagrams per second over the last few seconds."""
        if len(self.rate_samples) < 2:
            return 0.0
        (t0, n0), (t1, n1) = self.rate_samples[0], self.rate_samples[-1]
        return (n1 - n0) / (t1 - t0) if t1 > t0 else 0.0


class ForwardingTable:
    """Registration, forwarding decisions and counters (see the module docstring)."""

    def __init__(self, token: str, *, idle_s: float = IDLE_S, max_skew_s: float = MAX_SKEW_S,
                 source_rate_per_s: float = SOURCE_RATE_PER_S,
                 source_burst: float = SOURCE_BURST) -> None:
        self.token = token
        self.idle_s, self.max_skew_s = idle_s, max_skew_s
        self.source_rate_per_s, self.source_burst = source_rate_per_s, source_burst
        self.links: dict[int, LinkEntry] = {}
        self.drops: dict[str, int] = {r: 0 for r in DROP_REASONS}
        self.registrations = 0
        self.expired = 0
        self._nonces: dict[bytes, float] = {}           # nonce -> when it may be forgotten
        self._buckets: dict[Address, TokenBucket] = {}
        self._hello_buckets: dict[Address, TokenBucket] = {}

    # ------------------------------------------------------------------ decisions
    def receive(self, data: bytes, source: Address, now_s: float,
                wall_ns: int) -> tuple[Address, bytes] | None:
        """Where to send what for ``data`` from ``source`` (None: dropped and counted)."""
        if data.startswith(MAGIC_HELLO):
            return self._hello(data, source, now_s, wall_ns)
        wrapped = unwrap_data(data)
        if wrapped is not None:
            return self._forward(wrapped[0], data, source, now_s)
        echo = decode_echo(data)
        if echo is not None:
            return self._echo(echo[0], data, source, now_s)
        return self._drop("unregistered")

    def _drop(self, reason: str, link: LinkEntry | None = None) -> None:
        self.drops[reason] += 1
        if link is not None:
            link.dropped += 1
        return None

    def _sender(self, link_id: int, source: Address) -> tuple[LinkEntry, Endpoint] | None:
        link = self.links.get(link_id)
        if link is None:
            return None
        for ep in link.endpoints.values():
            if ep.address == source:
                return link, ep
        return None

    def _take(self, buckets: dict[Address, TokenBucket], source: Address, rate: float,
              burst: float, now_s: float) -> bool:
        bucket = buckets.get(source)
        if bucket is None:
            if len(buckets) >= MAX_SOURCES:
                return False
            bucket = buckets[source] = TokenBucket(rate, burst, now_s)
        return bucket.take(now_s)

    def _forward(self, link_id: int, data: bytes, source: Address,
                 now_s: float) -> tuple[Address, bytes] | None:
        found = self._sender(link_id, source)
        if found is None:
            return self._drop("unregistered")
        link, ep = found
        if not self._take(self._buckets, source, self.source_rate_per_s, self.source_burst, now_s):
            return self._drop("rate", link)
        ep.last_seen_s = now_s
        peer = next((p for p in link.endpoints.values() if p is not ep), None)
        if peer is None or ep.kind == KIND_PROBE:
            return self._drop("no_peer", link)
        link.forwarded += 1
        return peer.address, data

    def _echo(self, link_id: int, data: bytes, source: Address,
              now_s: float) -> tuple[Address, bytes] | None:
        found = self._sender(link_id, source)
        if found is None or found[1].kind != KIND_PROBE:
            return self._drop("unregistered")
        link, ep = found
        if not self._take(self._buckets, source, self.source_rate_per_s, self.source_burst, now_s):
            return self._drop("rate", link)
        ep.last_seen_s = now_s
        link.forwarded += 1
        return source, data

    def _hello(self, data: bytes, source: Address, now_s: float,
               wall_ns: int) -> tuple[Address, bytes] | None:
        hello = decode_hello(data)
        if hello is None:
            return self._drop("unregistered")
        if not self._take(self._hello_buckets, source, HELLO_RATE_PER_S, HELLO_RATE_PER_S, now_s):
            return self._drop("rate")
        if not verify_hello(self.token, data):
            return self._drop("hello_auth")
        if abs(hello.timestamp_ns - wall_ns) > self.max_skew_s * 1e9 or hello.nonce in self._nonces:
            return self._drop("hello_replay")
        link = self.links.get(hello.link_id)
        if link is None:
            link = self.links[hello.link_id] = LinkEntry(hello.link_id)
        ep = link.endpoints.get(hello.site_id)
        if ep is not None and hello.timestamp_ns <= ep.last_hello_ns:
            return self._drop("hello_replay", link)
        if ep is None and (len(link.endpoints) >= 2 or (hello.kind == KIND_PROBE and link.endpoints)
                           or any(e.kind == KIND_PROBE for e in link.endpoints.values())):
            if not link.endpoints:
                del self.links[hello.link_id]
            return self._drop("link_full", link)
        self._nonces[hello.nonce] = now_s + 2.0 * self.max_skew_s
        if ep is None:
            link.endpoints[hello.site_id] = Endpoint(hello.site_id, hello.kind, source, now_s,
                                                     hello.timestamp_ns)
        else:
            ep.address, ep.last_seen_s, ep.last_hello_ns = source, now_s, hello.timestamp_ns
        self.registrations += 1
        return source, encode_ack(self.token, hello)

    # ------------------------------------------------------------------ upkeep and status
    def tick(self, now_s: float) -> list[int]:
        """Forget idle endpoints (and empty links), old nonces and idle rate buckets;
        sample each link's rate. The ids of links that went away."""
        gone = []
        for link_id, link in list(self.links.items()):
            for site, ep in list(link.endpoints.items()):
                if now_s - ep.last_seen_s > self.idle_s:
                    del link.endpoints[site]
                    self.expired += 1
            if not link.endpoints:
                del self.links[link_id]
                gone.append(link_id)
            else:
                link.rate_samples.append((now_s, link.forwarded))
                while link.rate_samples and now_s - link.rate_samples[0][0] > RATE_WINDOW_S:
                    link.rate_samples.popleft()
        self._nonces = {n: t for n, t in self._nonces.items() if t > now_s}
        for buckets in (self._buckets, self._hello_buckets):
            for addr in [a for a, b in buckets.items() if now_s - b.stamp_s > self.idle_s]:
                del buckets[addr]
        return gone

    def status(self) -> dict:
        """The JSON status: per link endpoints, forwarded, dropped, rate; drops by reason."""
        return {
            "links": [{
                "link": link.link_id,
                "sites": sorted(link.endpoints),
                "endpoints": {str(s): f"{ep.address[0]}:{ep.address[1]}"
                              if isinstance(ep.address, tuple) else str(ep.address)
                              for s, ep in sorted(link.endpoints.items())},
                "kind": "probe" if any(e.kind == KIND_PROBE for e in link.endpoints.values())
                        else "sites",
                "forwarded": link.forwarded, "dropped": link.dropped,
                "rate_per_s": round(link.rate_per_s(), 1),
            } for link in sorted(self.links.values(), key=lambda l: l.link_id)],
            "dropped": dict(self.drops),
            "registrations": self.registrations,
            "expired": self.expired,
        }

