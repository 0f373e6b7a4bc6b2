"""Messages between the haptic loop process and the main process; none can block the loop.

Each message is a frozen dataclass declared once below with its tag byte; :func:`encode`
and :func:`decode` work for all of them, from the field types (``int``, ``float``,
``bool``, ``Vec3``, ``Vec3 | None`` packed by ``struct``; a last ``bytes``, ``str``,
``dict`` (JSON) or ``Session`` (pickle) field takes the rest). They travel over a
``SOCK_SEQPACKET`` Unix socket pair (:class:`Channel`): boundaries kept, both ends
non-blocking, a full buffer makes the *sender* drop and count, never wait. The snapshot
and trace shared memory are in :mod:`.shm` (re-exported here).
"""

from __future__ import annotations

import dataclasses
import json
import pickle
import socket
import struct
import typing
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

from ..engine.errors import CohapticError
from ..engine.session import Session
from ..engine.vec import ZERO3, Vec3
from .shm import STAT_NAMES, SeqlockBlock, SnapshotLayout, SnapshotReader, TraceRing

__all__ = [
    "Channel", "channel_pair", "IpcError", "Message", "MESSAGES", "encode", "decode",
    "encode_peer_packet_in", "peer_packet_out_fields",
    "PeerPacketIn", "DeviceSample", "SetHorizon", "BrowserHand", "DeviceLink", "SessionChange",
    "RecordStart", "RecordStop", "Quit", "PeerRestarted", "PeerPacketOut", "DeviceForce", "LogLine",
    "DeviceStatus", "SeqlockBlock", "SnapshotLayout", "SnapshotReader", "TraceRing",
    "STAT_NAMES", "MAX_MESSAGE_BYTES", "MAX_TEXT_BYTES",
]

MAX_MESSAGE_BYTES = 65536
MAX_TEXT_BYTES = 4000           # a log line is cut to this many UTF-8 bytes


class IpcError(CohapticError, ValueError):
    """A message that cannot be decoded (unknown tag, wrong size, bad payload)."""


class Message:
    """Base of every IPC message; ``TAG`` is its first byte on the wire."""

    TAG: ClassVar[int]


_M = TypeVar("_M", bound=type)
MESSAGES: dict[int, type] = {}        # tag -> message class
_FIXED_FORMATS = {int: "q", float: "d", bool: "?", Vec3: "3d", Vec3 | None: "?3d"}
_REST_TYPES = (bytes, str, dict, Session)


class _Codec:
    """The packing plan of one message class, built once from its field types."""

    def __init__(self, cls: type) -> None:
        hints = typing.get_type_hints(cls)
        names = [f.name for f in dataclasses.fields(cls)]
        self.fixed: list[tuple[str, str]] = []        # (field, "vec" | "opt" | "one")
        self.rest: tuple[str, Any] | None = None
        fmt = "<"
        for k, name in enumerate(names):
            t = hints[name]
            rest_type = typing.get_origin(t) or t
            if rest_type in _REST_TYPES and k == len(names) - 1:
                self.rest = (name, rest_type)
            elif t in _FIXED_FORMATS:
                self.fixed.append((name, "vec" if t == Vec3 else "opt" if t == Vec3 | None
                                   else "one"))
                fmt += _FIXED_FORMATS[t]
            else:
                raise TypeError(f"{cls.__name__}.{name}: no IPC encoding for {t!r}")
        self.struct = struct.Struct(fmt)
        self.cls = cls

    def encode(self, msg: Any) -> bytes:
        vals: list[Any] = []
        for name, t in self.fixed:
            v = getattr(msg, name)
            if t == "vec":
                vals += (v[0], v[1], v[2])
            elif t == "one":
                vals.append(v)
            else:
                p = ZERO3 if v is None else v
                vals += (v is not None, p[0], p[1], p[2])
        out = bytes((self.cls.TAG,)) + self.struct.pack(*vals)
        if self.rest is None:
            return out
        v, t = getattr(msg, self.rest[0]), self.rest[1]
        if t is bytes:
            return out + bytes(v)
        if t is str:
            return out + v.encode("utf-8", "replace")[:MAX_TEXT_BYTES]
        if t is dict:
            return out + json.dumps(v, separators=(",", ":")).encode()
        return out + pickle.dumps(v, protocol=pickle.HIGHEST_PROTOCOL)

    def decode(self, data: bytes) -> Any:
        end = 1 + self.struct.size
        if len(data) < end or (self.rest is None and len(data) != end):
            raise IpcError(f"{self.cls.__name__}: {len(data)} bytes, expected "
                           f"{'at least ' if self.rest else ''}{end}")
        vals = iter(self.struct.unpack_from(data, 1))
        fields: dict[str, Any] = {}
        for name, t in self.fixed:
            if t == "vec":
                fields[name] = (next(vals), next(vals), next(vals))
            elif t == "one":
                fields[name] = next(vals)
            else:
                present, p = next(vals), (next(vals), next(vals), next(vals))
                fields[name] = p if present else None
        if self.rest is not None:
            fields[self.rest[0]] = self._decode_rest(data[end:])
        return self.cls(**fields)

    def _decode_rest(self, raw: bytes) -> Any:
        t = self.rest[1] if self.rest else bytes
        if t is bytes:
            return raw
        if t is str:
            return raw.decode("utf-8", "replace")
        try:
            doc = json.loads(raw) if t is dict else pickle.loads(raw)
        except Exception as exc:          # json, pickle and unpickled-class errors alike
            raise IpcError(f"{self.cls.__name__}: undecodable payload: {exc!r}") from None
        if not isinstance(doc, t):
            raise IpcError(f"{self.cls.__name__}: payload is a {type(doc).__name__}, "
                           f"not a {t.__name__}")
        return doc


_CODECS: dict[int, _Codec] = {}


def _message(tag: bytes):
    """Declare a message class under a one-character tag."""
    def register(cls: _M) -> _M:
        t = tag[0]
        if t in MESSAGES:
            raise TypeError(f"IPC tag {tag!r} used twice ({MESSAGES[t].__name__}, {cls.__name__})")
        cls.TAG = t
        MESSAGES[t] = cls
        _CODECS[t] = _Codec(cls)
        return cls
    return register


def encode(msg: Message) -> bytes:
    """The wire form of ``msg``: its tag byte, then its fields."""
    return _CODECS[msg.TAG].encode(msg)


def decode(data: bytes) -> Message:
    """The message in ``data``; :class:`IpcError` if it is not a valid one."""
    if not data:
        raise IpcError("empty message")
    codec = _CODECS.get(data[0])
    if codec is None:
        raise IpcError(f"unknown tag {data[:1]!r}")
    try:
        return codec.decode(data)
    except struct.error as exc:
        raise IpcError(f"{codec.cls.__name__}: {exc}") from None


# ---------------------------------------------------------------- main -> loop
@_message(b"P")
@dataclass(frozen=True, slots=True)
class PeerPacketIn(Message):
    """A peer packet validated by the main process (``PACKET_SIZE`` bytes)."""
    data: bytes


@_message(b"S")
@dataclass(frozen=True, slots=True)
class DeviceSample(Message):
    """A websocket device's sample; ``received_s`` is the main process's monotonic clock
    at arrival, from which the loop ages the data (the stale-force rule)."""
    seq: int
    t_s: float
    position_m: Vec3
    velocity_m_per_s: Vec3 | None
    received_s: float


@_message(b"H")
@dataclass(frozen=True, slots=True)
class SetHorizon(Message):
    """The prediction horizon for one peer (thesis eq. 5.5), from the measured delay."""
    peer_id: int
    horizon_s: float


@_message(b"B")
@dataclass(frozen=True, slots=True)
class BrowserHand(Message):
    """The viewer's gizmo hand, or ``None`` when released."""
    position_m: Vec3 | None


@_message(b"D")
@dataclass(frozen=True, slots=True)
class DeviceLink(Message):
    """A websocket device attached (with its force limit) or detached."""
    attached: bool
    max_force_n: float


@_message(b"C")
@dataclass(frozen=True, slots=True)
class SessionChange(Message):
    """A validated new session (scheme or gains changed live)."""
    session: Session


@_message(b"R")
@dataclass(frozen=True, slots=True)
class RecordStart(Message):
    """Start writing trace rows to the ring."""


@_message(b"r")
@dataclass(frozen=True, slots=True)
class RecordStop(Message):
    """Stop writing trace rows."""


@_message(b"Q")
@dataclass(frozen=True, slots=True)
class Quit(Message):
    """Exit the loop cleanly."""


@_message(b"E")
@dataclass(frozen=True, slots=True)
class PeerRestarted(Message):
    """The bridge met a new instance (epoch) of ``peer_id``: its packet numbering starts
    again, so the receiver's ordering must forget the old one (thesis 9.2's newest-wins)."""
    peer_id: int


# ---------------------------------------------------------------- loop -> main
@_message(b"O")
@dataclass(frozen=True, slots=True)
class PeerPacketOut(Message):
    """A packet the loop built for peer ``dest``."""
    dest: int
    data: bytes


@_message(b"F")
@dataclass(frozen=True, slots=True)
class DeviceForce(Message):
    """The force for the websocket device, echoing the newest sample's seq and time."""
    seq: int
    t_s: float
    force_n: Vec3


@_message(b"L")
@dataclass(frozen=True, slots=True)
class LogLine(Message):
    """A line for the site's log."""
    text: str


@_message(b"V")
@dataclass(frozen=True, slots=True)
class DeviceStatus(Message):
    """A serial device's ``status()`` (sent at 10 Hz)."""
    status: dict


# ---------------------------------------------------------------- the per-packet fast paths
# The two messages of the main process's hot path (250 each per second at a site with two
# peers) skip the generic codec's per-field loop, field dict and frozen-dataclass
# construction. They produce and accept exactly the bytes the generic codec does (a tag
# byte, PeerPacketOut's ``<q`` dest, then the packet); ``tests/unit/test_ipc_messages.py``
# checks them against it.
_PEER_IN_TAG = bytes((PeerPacketIn.TAG,))
_PEER_OUT_TAG = PeerPacketOut.TAG
_PEER_OUT_DEST = struct.Struct("<q")
_PEER_OUT_MIN = 1 + _PEER_OUT_DEST.size


def encode_peer_packet_in(data: bytes) -> bytes:
    """``encode(PeerPacketIn(data))``, without building the message."""
    return _PEER_IN_TAG + data


def peer_packet_out_fields(raw: bytes) -> tuple[int, bytes] | None:
    """``(dest, data)`` of a raw ``PeerPacketOut`` as :func:`decode` would give them;
    None when ``raw`` is not a well-formed one (then :func:`decode` says what it is)."""
    if len(raw) < _PEER_OUT_MIN or raw[0] != _PEER_OUT_TAG:
        return None
    return _PEER_OUT_DEST.unpack_from(raw, 1)[0], raw[_PEER_OUT_MIN:]


# ---------------------------------------------------------------- the socket channel
class Channel:
    """One end of the message socket: ``send`` never blocks (drops and counts when full),
    ``recv`` returns None when nothing is waiting."""

    __slots__ = ("sock", "dropped", "sent", "closed")

    def __init__(self, sock: socket.socket) -> None:
        sock.setblocking(False)
        self.sock = sock
        self.dropped = 0
        self.sent = 0
        self.closed = False      # the other end has gone (EOF or reset)

    def send(self, msg: bytes) -> bool:
        """Send one encoded message; False (and counted in ``dropped``) if it would block."""
        try:
            self.sock.send(msg)
        except (BlockingIOError, InterruptedError):
            self.dropped += 1
            return False
        except OSError:                 # the other end is gone (shutdown in progress)
            self.dropped += 1
            return False
        self.sent += 1
        return True

    def post(self, msg: Message) -> bool:
        """Encode and :meth:`send` one message."""
        return self.send(encode(msg))

    def recv(self) -> bytes | None:
        """The next raw message, or None when nothing is waiting (or the peer is gone)."""
        try:
            msg = self.sock.recv(MAX_MESSAGE_BYTES)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError:
            self.closed = True
            return None
        if not msg:
            self.closed = True
            return None
        return msg

    def fileno(self) -> int:
        """The socket's file descriptor (for an event loop's reader)."""
        return self.sock.fileno()

    def close(self) -> None:
        """Close this end; the other end sees EOF."""
        self.sock.close()


def channel_pair() -> tuple[socket.socket, socket.socket]:
    """(main end, loop end) of a SEQPACKET pair with roomy buffers."""
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    for s in (a, b):
        for opt in (socket.SO_SNDBUF, socket.SO_RCVBUF):
            try:
                s.setsockopt(socket.SOL_SOCKET, opt, 1 << 20)
            except OSError:
                pass
    return a, b
