"""The channels between the haptic loop process and the main process; none can block the loop.

Two mechanisms, chosen for the two kinds of traffic:

* **Messages** (peer packets, device samples, commands one way; outgoing packets, device
  forces, log lines the other) go over a ``SOCK_SEQPACKET`` Unix socket pair: message
  boundaries are kept, both ends are non-blocking, and a full buffer makes the *sender*
  drop the message and count it (``drop-and-count``), never wait. Each message is one tag
  byte and a fixed ``struct`` payload (a pickled :class:`Session` for a live change).
* **State** (the newest :class:`SiteSnapshot` and the loop's timing statistics) is a
  fixed-layout block of float64 in shared memory guarded by a **seqlock**: the loop
  writes it every tick without waiting for anyone; a reader retries the rare copy that
  overlapped a write. Recorded trace rows go into a shared ring the main process drains.
"""

from __future__ import annotations

import json
import pickle
import socket
import struct
from multiprocessing import shared_memory
from typing import Any, Sequence

from ..engine.packet import PACKET_SIZE
from ..engine.session import SCHEMES, Session
from ..engine.site import PeerSnapshot, SiteSnapshot, SiteVE
from ..engine.trace import trace_columns

__all__ = [
    "Channel", "channel_pair", "SeqlockBlock", "SnapshotLayout", "TraceRing", "STAT_NAMES",
    "encode_sample", "encode_horizon", "encode_link_active", "encode_browser_hand",
    "encode_device", "encode_session", "encode_peer_packet", "encode_outgoing", "encode_force",
    "encode_log", "decode_session",
    "TAG_PEER", "TAG_SAMPLE", "TAG_HORIZON", "TAG_ACTIVE", "TAG_BROWSER", "TAG_DEVICE",
    "TAG_SESSION", "TAG_REC_START", "TAG_REC_STOP", "TAG_QUIT", "TAG_OUT", "TAG_FORCE", "TAG_LOG",
    "TAG_DEVICE_STATUS", "encode_device_status", "decode_device_status",
]

# ---------------------------------------------------------------- message tags
TAG_PEER = b"P"[0]        # main -> loop: 180 bytes of a validated PeerPacket
TAG_SAMPLE = b"S"[0]      # main -> loop: a device sample
TAG_HORIZON = b"H"[0]     # main -> loop: prediction horizon for one peer
TAG_ACTIVE = b"A"[0]      # main -> loop: link up/down hint
TAG_BROWSER = b"B"[0]     # main -> loop: the viewer's gizmo hand (or release)
TAG_DEVICE = b"D"[0]      # main -> loop: a websocket device attached / detached
TAG_SESSION = b"C"[0]     # main -> loop: a validated new session (scheme/gains)
TAG_REC_START = b"R"[0]   # main -> loop: start writing trace rows to the ring
TAG_REC_STOP = b"r"[0]    # main -> loop: stop
TAG_QUIT = b"Q"[0]        # main -> loop: exit cleanly
TAG_OUT = b"O"[0]         # loop -> main: (dest, packet bytes) to send to a peer
TAG_FORCE = b"F"[0]       # loop -> main: force for the websocket device
TAG_LOG = b"L"[0]         # loop -> main: a line for the site's log
TAG_DEVICE_STATUS = b"V"[0]  # loop -> main: a serial device's status() as JSON (10 Hz)

_SAMPLE = struct.Struct("<qd3d3dBd")    # seq, t_s, pos, vel, has_vel, received monotonic s
_HORIZON = struct.Struct("<Hd")
_ACTIVE = struct.Struct("<HB")
_BROWSER = struct.Struct("<B3d")
_DEVICE = struct.Struct("<Bd")          # attached, device max force (N)
_OUT = struct.Struct("<H")
_FORCE = struct.Struct("<qd3d")         # echoed seq, echoed t_s, force

MAX_MESSAGE_BYTES = 65536


def encode_peer_packet(data: bytes) -> bytes:
    return bytes((TAG_PEER,)) + data


def encode_sample(seq: int, t_s: float, pos: Sequence[float], vel: Sequence[float] | None,
                  received_s: float) -> bytes:
    v = vel if vel is not None else (0.0, 0.0, 0.0)
    return bytes((TAG_SAMPLE,)) + _SAMPLE.pack(seq, t_s, pos[0], pos[1], pos[2], v[0], v[1], v[2],
                                               vel is not None, received_s)


def decode_sample(msg: bytes) -> tuple[int, float, tuple, tuple | None, float]:
    seq, t, px, py, pz, vx, vy, vz, has_v, rx = _SAMPLE.unpack_from(msg, 1)
    return seq, t, (px, py, pz), ((vx, vy, vz) if has_v else None), rx


def encode_horizon(peer_id: int, horizon_s: float) -> bytes:
    return bytes((TAG_HORIZON,)) + _HORIZON.pack(peer_id, horizon_s)


def decode_horizon(msg: bytes) -> tuple[int, float]:
    return _HORIZON.unpack_from(msg, 1)


def encode_link_active(peer_id: int, active: bool) -> bytes:
    return bytes((TAG_ACTIVE,)) + _ACTIVE.pack(peer_id, bool(active))


def decode_link_active(msg: bytes) -> tuple[int, bool]:
    j, a = _ACTIVE.unpack_from(msg, 1)
    return j, bool(a)


def encode_browser_hand(position_m: Sequence[float] | None) -> bytes:
    p = position_m if position_m is not None else (0.0, 0.0, 0.0)
    return bytes((TAG_BROWSER,)) + _BROWSER.pack(position_m is not None, p[0], p[1], p[2])


def decode_browser_hand(msg: bytes) -> tuple[float, float, float] | None:
    on, x, y, z = _BROWSER.unpack_from(msg, 1)
    return (x, y, z) if on else None


def encode_device(attached: bool, max_force_n: float) -> bytes:
    return bytes((TAG_DEVICE,)) + _DEVICE.pack(bool(attached), max_force_n)


def decode_device(msg: bytes) -> tuple[bool, float]:
    a, f = _DEVICE.unpack_from(msg, 1)
    return bool(a), f


def encode_session(session: Session) -> bytes:
    return bytes((TAG_SESSION,)) + pickle.dumps(session, protocol=pickle.HIGHEST_PROTOCOL)


def decode_session(msg: bytes) -> Session:
    return pickle.loads(msg[1:])


def encode_outgoing(dest: int, data: bytes) -> bytes:
    return bytes((TAG_OUT,)) + _OUT.pack(dest) + data


def decode_outgoing(msg: bytes) -> tuple[int, bytes]:
    return _OUT.unpack_from(msg, 1)[0], msg[1 + _OUT.size:1 + _OUT.size + PACKET_SIZE]


def encode_force(seq: int, t_s: float, force: Sequence[float]) -> bytes:
    return bytes((TAG_FORCE,)) + _FORCE.pack(seq, t_s, force[0], force[1], force[2])


def decode_force(msg: bytes) -> tuple[int, float, tuple[float, float, float]]:
    seq, t, fx, fy, fz = _FORCE.unpack_from(msg, 1)
    return seq, t, (fx, fy, fz)


def encode_log(text: str) -> bytes:
    return bytes((TAG_LOG,)) + text.encode("utf-8", "replace")[:4000]


def encode_device_status(status: dict[str, Any]) -> bytes:
    return bytes((TAG_DEVICE_STATUS,)) + json.dumps(status, separators=(",", ":")).encode()


def decode_device_status(msg: bytes) -> dict[str, Any]:
    doc = json.loads(msg[1:])
    if not isinstance(doc, dict):
        raise ValueError("a device status must be a JSON object")
    return doc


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

    def recv(self) -> bytes | None:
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
        return self.sock.fileno()

    def close(self) -> None:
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


# ---------------------------------------------------------------- seqlock shared block
_SEQ = struct.Struct("<Q")


class SeqlockBlock:
    """A shared-memory block with one writer (the loop) and any number of readers.

    Writer: seq ← seq + 1 (odd: writing), payload, seq ← seq + 1 (even: stable).
    Reader: read seq, copy, read seq again; the copy is good if both are equal and even.
    """

    def __init__(self, size: int, *, name: str | None = None) -> None:
        self.size = size
        self.shm, self.owner = _open(_SEQ.size + size, name)
        self.buf = self.shm.buf
        self._seq = 0

    @property
    def name(self) -> str:
        return self.shm.name

    def write(self, pack_into: Any, *values: Any) -> None:
        """``pack_into(buffer, offset, *values)`` between the two sequence bumps."""
        buf = self.buf
        self._seq += 1
        _SEQ.pack_into(buf, 0, self._seq)
        pack_into(buf, _SEQ.size, *values)
        self._seq += 1
        _SEQ.pack_into(buf, 0, self._seq)

    def read(self, attempts: int = 100) -> bytes | None:
        """A consistent copy of the payload, or None if never written / kept colliding."""
        buf = self.buf
        for _ in range(attempts):
            s1 = _SEQ.unpack_from(buf, 0)[0]
            if s1 == 0:
                return None
            if s1 & 1:
                continue
            data = bytes(buf[_SEQ.size:_SEQ.size + self.size])
            if _SEQ.unpack_from(buf, 0)[0] == s1:
                return data
        return None

    def close(self) -> None:
        self.buf = None
        _close(self.shm, self.owner)


def _open(size: int, name: str | None) -> tuple[shared_memory.SharedMemory, bool]:
    """(block, owner): a new zeroed-header block of ``size`` bytes, or the creator's
    block ``name``.

    Only the creator unregisters a block (its :func:`_close` unlinks it). A spawned child
    shares its parent's resource tracker (``spawn_main(tracker_fd=...)``), whose registry
    is a set: attaching registers the name again (a no-op). A child must never
    unregister it: that empties the shared registry, and the creator's unlink then
    unregisters a name the tracker no longer holds, which the tracker reports at
    shutdown as a ``KeyError`` traceback per block (the cause of those tracebacks in
    the site logs, from the first version of this module)."""
    if name is not None:
        return shared_memory.SharedMemory(name=name), False
    shm = shared_memory.SharedMemory(create=True, size=size)
    shm.buf[:_SEQ.size] = _SEQ.pack(0)
    return shm, True


def _close(shm: shared_memory.SharedMemory, owner: bool) -> None:
    try:
        shm.close()
    except BufferError:          # a view is still alive somewhere; the OS frees it at exit
        pass
    if owner:
        try:
            shm.unlink()
        except FileNotFoundError:
            pass


# ---------------------------------------------------------------- snapshot layout
# Loop statistics published with every snapshot (all floats, in this order).
STAT_NAMES = (
    "wall_s", "rate_hz", "late_ticks", "resyncs",
    "lateness_p50_ms", "lateness_p99_ms", "lateness_p999_ms", "lateness_max_ms",
    "total_p50_ms", "total_p99_ms", "total_p999_ms", "total_max_ms", "total_late_ticks", "total_ticks",
    "step_p99_ms", "realtime", "nice",
    "device_attached", "device_age_s", "device_scale", "device_max_force_n",
    "device_fx_n", "device_fy_n", "device_fz_n", "device_clamped", "device_samples",
    "peer_packets", "peer_not_newer", "ipc_dropped", "ipc_bad", "session_errors",
    "recording", "browser_hand", "sim_scenario",
)
_FIXED = 33
_PER_PEER = 17


class SnapshotLayout:
    """The float64 layout of one site's snapshot + loop statistics, for its peer count."""

    def __init__(self, site_id: int, peer_ids: Sequence[int]) -> None:
        self.site_id = site_id
        self.peer_ids = tuple(peer_ids)
        self.n = _FIXED + _PER_PEER * len(self.peer_ids) + len(STAT_NAMES)
        self.struct = struct.Struct(f"<{self.n}d")
        self.size = self.struct.size

    def values(self, site: SiteVE, stats: Sequence[float]) -> list[float]:
        """The flat values of ``site`` after a tick (the fields of ``SiteVE.snapshot``)."""
        now = site.time_s
        v: list[float] = [float(site.tick), now, float(SCHEMES.index(site.session.scheme))]
        v += site.box_pos
        v += site.box_vel
        v += site.hip_pos
        v += site.hip_vel
        v += site.user_force
        v += site.local_force
        v += site.sync_force
        v += site.wall_force
        v += (float(site.contact), float(site.wall_contact), float(site.force_clipped))
        v += site.sent_pos
        for j in self.peer_ids:
            ln = site.links[j]
            v.append(float(j))
            v += ln.copy_pos
            v += ln.copy_vel
            v += ln.hip_pos
            v += (ln.weight, ln.age_s(now) if ln.packet is not None else -1.0,
                  float(ln.extrapolating), site.horizon_s[j])
            v += site.peer_force[j]
        v += stats
        return v

    def decode(self, data: bytes) -> tuple[SiteSnapshot, dict[str, float]]:
        v = self.struct.unpack(data)

        def t3(k: int) -> tuple[float, float, float]:
            return (v[k], v[k + 1], v[k + 2])

        peers = []
        k = _FIXED
        for _ in self.peer_ids:
            peers.append(PeerSnapshot(
                site_id=int(v[k]), copy_pos=t3(k + 1), copy_vel=t3(k + 4), hip_pos=t3(k + 7),
                weight=v[k + 10], age_s=v[k + 11], extrapolating=bool(v[k + 12]),
                prediction_horizon_s=v[k + 13], coupling_force=t3(k + 14)))
            k += _PER_PEER
        snap = SiteSnapshot(
            site_id=self.site_id, tick=int(v[0]), time_s=v[1], scheme=SCHEMES[int(v[2])],
            box_pos=t3(3), box_vel=t3(6), hip_pos=t3(9), hip_vel=t3(12), user_force=t3(15),
            local_force=t3(18), sync_force=t3(21), wall_force=t3(24),
            contact=bool(v[27]), wall_contact=bool(v[28]), force_clipped=bool(v[29]),
            predicted_pos=t3(30), peers=tuple(peers))
        stats = dict(zip(STAT_NAMES, v[k:]))
        return snap, stats


# ---------------------------------------------------------------- trace ring
class TraceRing:
    """Shared ring of trace rows (:mod:`cohaptic.engine.trace` columns for one site).

    The loop appends one row per tick while recording; the main process copies out what
    is new every few tens of milliseconds. Header: total rows ever written (u64).
    """

    def __init__(self, site_id: int, capacity: int = 16384, *, name: str | None = None) -> None:
        self.columns = trace_columns([site_id])
        self.width = len(self.columns)
        self.capacity = capacity
        self.row = struct.Struct(f"<{self.width}d")
        size = _SEQ.size + capacity * self.row.size
        self.shm, self.owner = _open(size, name)
        self.buf = self.shm.buf
        self.count = 0          # writer's count

    @property
    def name(self) -> str:
        return self.shm.name

    @staticmethod
    def columns_for(site_id: int) -> list[str]:
        return trace_columns([site_id])

    def append(self, values: Sequence[float]) -> None:
        self.row.pack_into(self.buf, _SEQ.size + (self.count % self.capacity) * self.row.size,
                           *values)
        self.count += 1
        _SEQ.pack_into(self.buf, 0, self.count)

    def written(self) -> int:
        return _SEQ.unpack_from(self.buf, 0)[0]

    def read_since(self, start: int) -> tuple[list[tuple[float, ...]], int, int]:
        """(rows written since ``start``, new position, rows lost to overrun)."""
        end = self.written()
        lost = max(0, end - start - self.capacity)
        first = start + lost
        rows = [self.row.unpack_from(self.buf, _SEQ.size + (k % self.capacity) * self.row.size)
                for k in range(first, end)]
        return rows, end, lost

    def close(self) -> None:
        self.buf = None
        _close(self.shm, self.owner)

