"""The datagram transport: one peer frame per UDP datagram, sealed per connection.

A site listens on one UDP port (``--udp-port``). Every linked peer gets its own socket on
that port, connected to the peer's address (``SO_REUSEPORT``: the kernel hands a
datagram to the socket connected to its source), so a stranger's flood fills the
strangers' socket's buffer, not the peer's; the strangers' socket is read within a budget
(:data:`STRANGER_READS_PER_WINDOW` per :data:`STRANGER_WINDOW_S`) and what the kernel
drops unread is counted from ``SO_RXQ_OVFL``. Sockets are read with ``add_reader`` on the
main process's event loop, next to the websocket they replace. Wire layout (12-byte
header, then the ChaCha20-Poly1305-sealed frame, the header as associated data):
``docs/bridge.md`` (transports).
"""

from __future__ import annotations

import asyncio
import errno
import math
import socket
import struct
import time
from typing import Any, Callable

from .frames import PACKET_FRAME_SIZE
from .link_keys import TAG_BYTES

__all__ = ["DGRAM_VERSION", "KIND_FRAME", "KIND_PROBE", "HEADER", "FRAME_DATAGRAM_SIZE",
           "PROBE_DATAGRAM_SIZE", "DatagramError", "DatagramEndpoint", "PeerSocket",
           "TokenBucket", "encode_header", "decode_header", "PROBE", "FLAG_HEARS"]

DGRAM_VERSION = 1
KIND_FRAME, KIND_PROBE = 0xC1, 0xC2
HEADER = struct.Struct("<BBHQ")              # kind, version, sender site, counter
PROBE = struct.Struct("<H")                  # a probe's plaintext: the sender's flags
FLAG_HEARS = 1                               # "your datagrams reach me" (frames and probes)
FRAME_DATAGRAM_SIZE = HEADER.size + PACKET_FRAME_SIZE + TAG_BYTES
PROBE_DATAGRAM_SIZE = HEADER.size + PROBE.size + TAG_BYTES
MAX_DATAGRAM = 2048                          # read buffer: anything longer is cut, then refused
STRANGER_WINDOW_S = 0.1
STRANGER_READS_PER_WINDOW = 200              # 2000 datagrams/s from strangers, at most, are read
STRANGER_READS_PER_WAKE = 32
PEER_READS_PER_WAKE = 64
STRANGER_RATE_PER_S, STRANGER_BURST = 20.0, 20.0
_SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)     # Linux: the socket's drop count, per read
_CMSG_SPACE = socket.CMSG_SPACE(4)


class DatagramError(OSError):
    """The datagram port cannot be used (the text names the address and why)."""


def encode_header(kind: int, site_id: int, counter: int) -> bytes:
    """The clear header of a datagram (also its associated data)."""
    return HEADER.pack(kind, DGRAM_VERSION, site_id, counter)


def decode_header(data: bytes) -> tuple[int, int, int] | None:
    """``(kind, site, counter)`` of a datagram of a known kind and version, else None."""
    if len(data) < HEADER.size:
        return None
    kind, version, site, counter = HEADER.unpack_from(data)
    if version != DGRAM_VERSION or kind not in (KIND_FRAME, KIND_PROBE):
        return None
    return kind, site, counter


class TokenBucket:
    """``rate_per_s`` tokens a second up to ``burst``; :meth:`take` spends one."""

    __slots__ = ("rate_per_s", "burst", "level", "_t")

    def __init__(self, rate_per_s: float, burst: float) -> None:
        self.rate_per_s, self.burst = rate_per_s, burst
        self.level, self._t = burst, -math.inf

    def take(self, now_s: float) -> bool:
        """Spend a token at ``now_s``; False when the source is over its budget."""
        if math.isfinite(self._t):
            self.level = min(self.burst, self.level + (now_s - self._t) * self.rate_per_s)
        self._t = now_s
        if self.level >= 1.0:
            self.level -= 1.0
            return True
        return False


def _drops(ancdata: list[tuple[int, int, bytes]]) -> int | None:
    for level, kind, data in ancdata:
        if level == socket.SOL_SOCKET and kind == _SO_RXQ_OVFL and len(data) >= 4:
            return int.from_bytes(data[:4], "little")
    return None


def _udp_socket(family: int) -> socket.socket:
    s = socket.socket(family, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    try:
        s.setsockopt(socket.SOL_SOCKET, _SO_RXQ_OVFL, 1)
    except OSError:               # pragma: no cover - not Linux
        pass
    s.setblocking(False)
    return s


class PeerSocket:
    """One peer's socket: bound to the site's port, connected to the peer's address.
    ``on_datagram(data, now_s)`` is called for each datagram read; sends never block (a
    full buffer drops the datagram and counts it)."""

    def __init__(self, endpoint: "DatagramEndpoint", peer_addr: tuple[Any, ...],
                 on_datagram: Callable[[bytes, float], None]) -> None:
        self.endpoint = endpoint
        self.peer_addr = peer_addr
        self.on_datagram = on_datagram
        self.tx = self.tx_dropped = self.tx_refused = self.rx = self.rx_refused = 0
        self.kernel_drops = 0
        s = _udp_socket(endpoint.family)
        try:
            s.bind(endpoint.local_addr)
            s.connect(peer_addr)
        except OSError as exc:
            s.close()
            raise DatagramError(exc.errno, f"datagram socket {endpoint.local_addr[0]}:"
                                f"{endpoint.port} -> {peer_addr[0]}:{peer_addr[1]}: "
                                f"{exc.strerror}") from None
        self.sock: socket.socket | None = s
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(s.fileno(), self._readable)

    def send(self, data: bytes) -> bool:
        """Send one datagram; False (counted) if the buffer is full or the peer's port
        answered "unreachable" (ICMP, reported on a connected socket)."""
        s = self.sock
        if s is None:
            return False
        try:
            s.send(data)
        except BlockingIOError:
            self.tx_dropped += 1
            return False
        except ConnectionRefusedError:
            self.tx_refused += 1
            return False
        except OSError:
            self.tx_dropped += 1
            return False
        self.tx += 1
        return True

    def _readable(self) -> None:
        s = self.sock
        if s is None:
            return
        for _ in range(PEER_READS_PER_WAKE):
            try:
                data, anc, _flags, _addr = s.recvmsg(MAX_DATAGRAM, _CMSG_SPACE)
            except BlockingIOError:
                return
            except ConnectionRefusedError:     # an earlier send met a closed port
                self.rx_refused += 1
                continue
            except OSError:
                return
            d = _drops(anc)
            if d is not None and d > self.kernel_drops:
                self.endpoint.count("udp_unread", d - self.kernel_drops)
                self.kernel_drops = d
            self.rx += 1
            # stamped as read, each: a datagram that came in while this loop was preempted
            # must not take an earlier arrival time (the RTT echo would come out short)
            self.on_datagram(data, time.monotonic())

    def close(self) -> None:
        """Stop reading and close the socket (idempotent)."""
        s, self.sock = self.sock, None
        if s is not None:
            try:
                self._loop.remove_reader(s.fileno())
            except (ValueError, RuntimeError):   # the loop is already closed
                pass
            s.close()
            self.endpoint.forget(self)

    def stats(self) -> dict[str, int]:
        """Counters for ``/api/metrics``."""
        return {"tx": self.tx, "tx_dropped": self.tx_dropped, "tx_refused": self.tx_refused,
                "rx": self.rx, "rx_refused": self.rx_refused, "kernel_drops": self.kernel_drops}


class DatagramEndpoint:
    """The site's UDP port: bound at construction (a port in use is a
    :class:`DatagramError` naming it), read once :meth:`start` runs on the event loop."""

    def __init__(self, host: str, port: int, count: Callable[[str, int], None]) -> None:
        if not 0 <= port < 65536:
            raise DatagramError(errno.EINVAL, f"--udp-port {port} is not a valid port")
        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
        except socket.gaierror as exc:
            raise DatagramError(errno.EINVAL, f"datagram host {host!r}: {exc.strerror}") from None
        family, _, _, _, addr = infos[0]
        self.family = family
        self.count = count
        # a plain bind first: it fails if anyone holds the port (with SO_REUSEPORT or not),
        # where a SO_REUSEPORT bind would quietly share it with another process of ours
        probe = socket.socket(family, socket.SOCK_DGRAM)
        try:
            probe.bind(addr)
            addr = probe.getsockname()
        except OSError as exc:
            raise DatagramError(exc.errno or errno.EADDRINUSE,
                                f"cannot listen for datagrams on {host}:{port} (--udp-port): "
                                f"{exc.strerror}") from None
        finally:
            probe.close()
        self.local_addr: tuple[Any, ...] = addr
        self.port: int = addr[1]
        self.host = host
        s = _udp_socket(family)
        try:
            s.bind(addr)
        except OSError as exc:
            s.close()
            raise DatagramError(exc.errno or errno.EADDRINUSE,
                                f"cannot listen for datagrams on {host}:{self.port} "
                                f"(--udp-port): {exc.strerror}") from None
        self.sock: socket.socket | None = s
        self._loop: asyncio.AbstractEventLoop | None = None
        self._by_addr: dict[tuple[Any, ...], PeerSocket] = {}
        self._buckets: dict[Any, TokenBucket] = {}
        self._window_start = -math.inf
        self._window_reads = 0
        self._paused = False
        self.kernel_drops = 0
        self.stranger_reads = 0

    def start(self) -> None:
        """Read the strangers' socket on the running event loop."""
        self._loop = asyncio.get_running_loop()
        if self.sock is not None:
            self._loop.add_reader(self.sock.fileno(), self._readable)

    def open_peer(self, peer_addr: tuple[Any, ...],
                  on_datagram: Callable[[bytes, float], None]) -> PeerSocket:
        """A socket of this port connected to ``peer_addr`` (raises :class:`DatagramError`)."""
        ps = PeerSocket(self, peer_addr, on_datagram)
        self._by_addr[peer_addr[:2]] = ps
        return ps

    def forget(self, ps: PeerSocket) -> None:
        """``ps`` closed: datagrams from its address are strangers' again."""
        if self._by_addr.get(ps.peer_addr[:2]) is ps:
            del self._by_addr[ps.peer_addr[:2]]

    def _readable(self) -> None:
        s = self.sock
        if s is None or self._paused:
            return
        now = time.monotonic()
        if now - self._window_start >= STRANGER_WINDOW_S:
            self._window_start, self._window_reads = now, 0
        for _ in range(STRANGER_READS_PER_WAKE):
            if self._window_reads >= STRANGER_READS_PER_WINDOW:
                self._pause()
                return
            try:
                data, anc, _flags, addr = s.recvmsg(MAX_DATAGRAM, _CMSG_SPACE)
            except BlockingIOError:
                return
            except OSError:
                return
            self._window_reads += 1
            self.stranger_reads += 1
            d = _drops(anc)
            if d is not None and d > self.kernel_drops:
                self.count("udp_unread", d - self.kernel_drops)
                self.kernel_drops = d
            self._from_stranger(data, addr, time.monotonic())

    def _from_stranger(self, data: bytes, addr: tuple[Any, ...], now_s: float) -> None:
        """A peer whose datagram beat its socket's opening goes to it; anyone else is
        counted: ``udp_source``, or ``udp_rate`` past its own budget."""
        ps = self._by_addr.get(addr[:2])
        if ps is not None:
            ps.on_datagram(data, now_s)
            return
        key = addr[0]
        bucket = self._buckets.get(key)
        if bucket is None:
            if len(self._buckets) >= 1024:     # a spoofed spread of sources: start again
                self._buckets.clear()
            bucket = self._buckets[key] = TokenBucket(STRANGER_RATE_PER_S, STRANGER_BURST)
        self.count("udp_source" if bucket.take(now_s) else "udp_rate", 1)

    def _pause(self) -> None:
        """Over the read budget: leave the rest to the kernel until the window ends."""
        assert self._loop is not None and self.sock is not None
        self._paused = True
        self._loop.remove_reader(self.sock.fileno())
        rest = self._window_start + STRANGER_WINDOW_S - time.monotonic()
        self._loop.call_later(max(0.0, rest), self._resume)

    def _resume(self) -> None:
        self._paused = False
        if self.sock is not None and self._loop is not None:
            self._loop.add_reader(self.sock.fileno(), self._readable)

    def close(self) -> None:
        """Close every socket of the port."""
        for ps in list(self._by_addr.values()):
            ps.close()
        s, self.sock = self.sock, None
        if s is not None:
            if self._loop is not None and not self._paused:
                try:
                    self._loop.remove_reader(s.fileno())
                except (ValueError, RuntimeError):
                    pass
            s.close()

    def stats(self) -> dict[str, int]:
        """The strangers' socket's counters for ``/api/metrics``."""
        return {"port": self.port, "stranger_reads": self.stranger_reads,
                "stranger_kernel_drops": self.kernel_drops}
