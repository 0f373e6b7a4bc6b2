"""The peer packet: what one site tells another every packet period (Ch 3.1.2, 5, 9.2).

One typed record, used by the simulator and, unchanged, on the wire between site
servers: the sender's HIP, the copy state it transmits (predicted under the predictive
schemes, eq 5.5), its local interaction force (the feedforward term, §5.2.2), its contact
flag, the timestamps that measure the link (send time, echo of the newest packet received,
hold), the force a ``centralized`` client renders, and the passivity backstop's port
energies. Fixed 212-byte little-endian layout: ``docs/engine.md`` (peer packet wire format).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from .errors import PacketError
from .vec import Vec3

__all__ = ["PeerPacket", "RelayedHand", "PROTOCOL_VERSION", "PACKET_SIZE"]

PROTOCOL_VERSION = 2
_MAGIC = b"CHP1"
_STRUCT = struct.Struct("<4sBBHIddd22d")
PACKET_SIZE = _STRUCT.size
_F_CONTACT, _F_PREDICTED = 1, 2

Energy4 = tuple[float, float, float, float]
_Z: Vec3 = (0.0, 0.0, 0.0)
_Z4: Energy4 = (0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class RelayedHand:
    """A leaf's hand as a star's hub holds it, forwarded to the other leaves (Fig 8.1)."""

    site_id: int
    hip_pos: Vec3
    hip_vel: Vec3
    interaction_force: Vec3 = _Z


@dataclass(frozen=True, slots=True)
class PeerPacket:
    site_id: int
    seq: int
    send_time_s: float
    hip_pos: Vec3
    hip_vel: Vec3
    copy_pos: Vec3
    copy_vel: Vec3
    interaction_force: Vec3 = _Z
    contact: bool = False
    predicted: bool = False
    user_force: Vec3 = _Z
    echo_time_s: float = -1.0       # send_time_s of the newest packet from the destination; < 0: none yet
    echo_hold_s: float = 0.0        # how long the sender held that packet before this send
    energy: Energy4 = _Z4           # sender's port energies for this link (passivity.py), J
    relayed: tuple[RelayedHand, ...] = ()   # a relaying hub: the other leaves' hands (not on the wire)

    def to_bytes(self) -> bytes:
        """The packet's fixed-size wire form (``docs/engine.md``)."""
        flags = (_F_CONTACT if self.contact else 0) | (_F_PREDICTED if self.predicted else 0)
        return _STRUCT.pack(
            _MAGIC, PROTOCOL_VERSION, flags, self.site_id, self.seq & 0xFFFFFFFF,
            self.send_time_s, self.echo_time_s, self.echo_hold_s,
            *self.hip_pos, *self.hip_vel, *self.copy_pos, *self.copy_vel,
            *self.interaction_force, *self.user_force, *self.energy,
        )

    @staticmethod
    def from_bytes(data: bytes) -> "PeerPacket":
        """Decode and validate; raises :class:`PacketError` with a countable reason."""
        if len(data) != PACKET_SIZE:
            raise PacketError("size", f"expected {PACKET_SIZE} bytes, got {len(data)}")
        magic, version, flags, site_id, seq, t, echo_t, hold, *v = _STRUCT.unpack(data)
        if magic != _MAGIC:
            raise PacketError("magic", f"bad magic {magic!r}")
        if version != PROTOCOL_VERSION:
            raise PacketError("version", f"protocol version {version}, expected {PROTOCOL_VERSION}")
        if not all(math.isfinite(x) for x in (t, echo_t, hold, *v)):
            raise PacketError("non_finite", "a field is NaN or infinite")
        return PeerPacket(
            site_id=site_id, seq=seq, send_time_s=t,
            hip_pos=(v[0], v[1], v[2]), hip_vel=(v[3], v[4], v[5]),
            copy_pos=(v[6], v[7], v[8]), copy_vel=(v[9], v[10], v[11]),
            interaction_force=(v[12], v[13], v[14]), user_force=(v[15], v[16], v[17]),
            contact=bool(flags & _F_CONTACT), predicted=bool(flags & _F_PREDICTED),
            echo_time_s=echo_t, echo_hold_s=hold, energy=(v[18], v[19], v[20], v[21]),
        )
