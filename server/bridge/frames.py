"""The peer bridge's binary wire frame: a 36-byte link header, then the peer packet.

The packet's own stamps are the *loop's* clock (tick × Tc), which the bridge cannot read
without a round trip through the IPC, so the bridge wraps each packet, unchanged, in a
header on its own monotonic clock: per-connection sequence number, the sender's epoch,
the send time, and the echo of the newest frame received from the destination with how
long it was held (RTT by timestamp echo, like NTP). Layout: ``docs/bridge.md`` (wire
format). Decoding raises only :class:`~cohaptic.engine.errors.PacketError`, whose
``reason`` (``size``, ``kind``, ``version``, ``non_finite``, ``range``) counts rejections.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from ..engine.errors import PacketError
from ..engine.packet import PACKET_SIZE

__all__ = [
    "FRAME_VERSION", "KIND_PACKET", "HEADER_SIZE", "PACKET_FRAME_SIZE", "MAX_CONTROL_BYTES",
    "MAX_ECHO_HOLD_S", "FrameHeader", "encode_packet_frame", "decode_packet_frame",
]

FRAME_VERSION = 2
KIND_PACKET = 1
_HEADER = struct.Struct("<BBHIIddd")
HEADER_SIZE = _HEADER.size                      # 36
PACKET_FRAME_SIZE = HEADER_SIZE + PACKET_SIZE   # the only binary frame there is
MAX_CONTROL_BYTES = 64 * 1024                   # a JSON control frame (a session is ~2 KB)
MAX_ECHO_HOLD_S = 60.0                          # a hold longer than this is corrupt, not slow


@dataclass(frozen=True, slots=True)
class FrameHeader:
    seq: int
    send_time_s: float
    echo_time_s: float
    echo_hold_s: float
    epoch: int = 0
    flags: int = 0              # FLAG_HEARS (datagram.py): the sender hears our datagrams


def encode_packet_frame(seq: int, send_time_s: float, echo_time_s: float, echo_hold_s: float,
                        packet: bytes, epoch: int = 0, flags: int = 0) -> bytes:
    """The binary frame for one peer packet (``packet`` is ``PeerPacket.to_bytes()``)."""
    return _HEADER.pack(KIND_PACKET, FRAME_VERSION, flags & 0xFFFF, seq & 0xFFFFFFFF,
                        epoch & 0xFFFFFFFF,
                        send_time_s, echo_time_s, echo_hold_s) + packet


def decode_packet_frame(data: bytes) -> tuple[FrameHeader, bytes]:
    """Split and check a frame's header; the payload is validated by ``PeerPacket``."""
    if len(data) != PACKET_FRAME_SIZE:
        raise PacketError("size", f"expected a {PACKET_FRAME_SIZE}-byte frame, got {len(data)}")
    kind, version, flags, seq, epoch, t, echo_t, hold = _HEADER.unpack_from(data)
    if kind != KIND_PACKET:
        raise PacketError("kind", f"unknown frame kind {kind}")
    if version != FRAME_VERSION:
        raise PacketError("version", f"frame version {version}, expected {FRAME_VERSION}")
    if not (math.isfinite(t) and math.isfinite(echo_t) and math.isfinite(hold)):
        raise PacketError("non_finite", "a frame timestamp is NaN or infinite")
    if not 0.0 <= hold <= MAX_ECHO_HOLD_S:
        raise PacketError("range", f"echo hold {hold!r} s is outside [0, {MAX_ECHO_HOLD_S:g}]")
    return FrameHeader(seq, t, echo_t, hold, epoch, flags), data[HEADER_SIZE:]
