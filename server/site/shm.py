"""Shared memory between the haptic loop and its readers: snapshot block and trace ring.

The loop writes the newest :class:`SiteSnapshot` and its timing statistics every few ticks into
a float64 block guarded by a seqlock (:class:`SeqlockBlock`); any process can read it with
:class:`SnapshotReader` without ever making the loop wait. The block's layout is derived
from the fields of :class:`SiteSnapshot` and :class:`PeerSnapshot`, not written by hand.
Recorded trace rows go into a shared ring (:class:`TraceRing`) that the main process drains.
Lifetime and resource-tracker rules: ``docs/site.md``.
"""

from __future__ import annotations

import asyncio
import dataclasses
import struct
import time
import typing
from multiprocessing import shared_memory
from operator import attrgetter
from typing import Any, Callable, Sequence

from ..engine.session import SCHEMES
from ..engine.environment import PeerSnapshot, SiteSnapshot, SiteVE
from ..engine.trace import trace_columns
from ..engine.vec import Vec3

__all__ = ["SeqlockBlock", "SnapshotLayout", "SnapshotReader", "TraceRing", "STAT_NAMES"]

_SEQ = struct.Struct("<Q")
_BUSY = object()        # SeqlockBlock._copy: every attempt met a write in progress


class _Patience:
    """How long a reader keeps retrying a block held by a write: the clock starts at the
    first busy round (an uncontended read never looks at it) and runs ``patience_s``."""

    __slots__ = ("patience_s", "deadline")

    def __init__(self, patience_s: float) -> None:
        self.patience_s = patience_s
        self.deadline: float | None = None

    def spent(self) -> bool:
        """True once ``patience_s`` has passed since the first call."""
        now = time.monotonic()
        if self.deadline is None:
            self.deadline = now + self.patience_s
            return False
        return now >= self.deadline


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
        """The block's name, for another process to attach with ``name=``."""
        return self.shm.name

    def write(self, pack_into: Any, *values: Any) -> None:
        """``pack_into(buffer, offset, *values)`` between the two sequence bumps."""
        buf = self.buf
        self._seq += 1
        _SEQ.pack_into(buf, 0, self._seq)
        pack_into(buf, _SEQ.size, *values)
        self._seq += 1
        _SEQ.pack_into(buf, 0, self._seq)

    def read(self, attempts: int = 100, patience_s: float = 0.005) -> bytes | None:
        """A consistent copy of the payload, or None if never written / kept colliding.

        A writer preempted mid-write (seq odd) on a loaded machine can hold the block for
        milliseconds, far longer than ``attempts`` spins: the reader then yields its core
        and tries again for up to ``patience_s`` rather than give up and leave its caller
        with an old snapshot."""
        patience = _Patience(patience_s)
        while (got := self._copy(attempts)) is _BUSY:
            if patience.spent():
                return None
            time.sleep(0)
        return got  # type: ignore[return-value]

    async def read_async(self, attempts: int = 100, patience_s: float = 0.005) -> bytes | None:
        """:meth:`read` for a reader on an event loop: while a write is in progress it
        gives the loop back (one ``asyncio.sleep(0)`` per round) instead of yielding
        the core, so the peer links' callbacks run while the writer finishes."""
        patience = _Patience(patience_s)
        while (got := self._copy(attempts)) is _BUSY:
            if patience.spent():
                return None
            await asyncio.sleep(0)
        return got  # type: ignore[return-value]

    def _copy(self, attempts: int) -> bytes | None | object:
        """Up to ``attempts`` tries at a consistent copy: the payload, None if never
        written, or :data:`_BUSY` if every try met a write."""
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
        return _BUSY

    def close(self) -> None:
        """Detach; the creator also unlinks the block."""
        self.buf = None
        _close(self.shm, self.owner)


def _open(size: int, name: str | None) -> tuple[shared_memory.SharedMemory, bool]:
    """(block, owner): a new zeroed-header block of ``size`` bytes, or the creator's
    block ``name``. Only the creator unregisters a block (its :func:`_close` unlinks it);
    a child attaching must never unregister it (see ``docs/site.md``, shared memory)."""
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
    "peer_range", "recoveries", "order_resets",
)

# Where a snapshot field comes from on a stepped SiteVE when it is not the same-named
# attribute (``SiteVE.snapshot`` is the reference; the layout test holds them equal).
_SITE_SOURCE = {"scheme": "session.scheme", "predicted_pos": "sent_pos"}
_PEER_SOURCE: dict[str, Callable[[SiteVE, Any, int, float], Any]] = {
    "site_id": lambda site, ln, j, now: j,
    "copy_pos": lambda site, ln, j, now: ln.copy_pos,
    "copy_vel": lambda site, ln, j, now: ln.copy_vel,
    "hip_pos": lambda site, ln, j, now: ln.hip_pos,
    "weight": lambda site, ln, j, now: ln.weight,
    "age_s": lambda site, ln, j, now: ln.age_s(now) if ln.packet is not None else -1.0,
    "extrapolating": lambda site, ln, j, now: ln.extrapolating,
    "prediction_horizon_s": lambda site, ln, j, now: site.horizon_s[j],
    "coupling_force": lambda site, ln, j, now: site.peer_force[j],
}


def _plan(cls: type, skip: tuple[str, ...]) -> list[tuple[str, str]]:
    """(field, kind) in declaration order; kind is ``vec`` (3 floats), ``scheme`` (index
    into :data:`SCHEMES`), ``int``, ``bool`` or ``float`` (1 float)."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        t = hints[f.name]
        kind = ("vec" if t == Vec3 else "scheme" if f.name == "scheme" else
                {int: "int", bool: "bool", float: "float"}.get(t))
        if kind is None:
            raise TypeError(f"{cls.__name__}.{f.name}: no float64 layout for {t!r}")
        out.append((f.name, kind))
    return out


_SITE_PLAN = _plan(SiteSnapshot, ("site_id", "peers"))
_PEER_PLAN = _plan(PeerSnapshot, ())
if set(_PEER_SOURCE) != {name for name, _ in _PEER_PLAN}:
    raise TypeError("shm._PEER_SOURCE must name every PeerSnapshot field")
_WIDTH = {"vec": 3, "scheme": 1, "int": 1, "bool": 1, "float": 1}
_FIXED = sum(_WIDTH[k] for _, k in _SITE_PLAN)
_PER_PEER = sum(_WIDTH[k] for _, k in _PEER_PLAN)
_SITE_GET = attrgetter(*(_SITE_SOURCE.get(name, name) for name, _ in _SITE_PLAN))
_SITE_KINDS = tuple(k for _, k in _SITE_PLAN)
_PEER_GETS = tuple((_PEER_SOURCE[name], k) for name, k in _PEER_PLAN)


def _flatten(out: list[float], kinds: Sequence[str], values: Sequence[Any]) -> None:
    for kind, val in zip(kinds, values):
        if kind == "vec":
            out += val
        elif kind == "scheme":
            out.append(float(SCHEMES.index(val)))
        else:
            out.append(float(val))


def _unflatten(v: Sequence[float], k: int, plan: Sequence[tuple[str, str]]) -> tuple[dict, int]:
    fields: dict[str, Any] = {}
    for name, kind in plan:
        if kind == "vec":
            fields[name] = (v[k], v[k + 1], v[k + 2])
            k += 3
            continue
        x = v[k]
        fields[name] = (SCHEMES[int(x)] if kind == "scheme" else int(x) if kind == "int"
                        else bool(x) if kind == "bool" else x)
        k += 1
    return fields, k


class SnapshotLayout:
    """The float64 layout of one site's snapshot + loop statistics, for its peer count:
    the :class:`SiteSnapshot` fields in order, one block of :class:`PeerSnapshot` fields
    per peer, then :data:`STAT_NAMES`."""

    def __init__(self, site_id: int, peer_ids: Sequence[int]) -> None:
        self.site_id = site_id
        self.peer_ids = tuple(peer_ids)
        self.n = _FIXED + _PER_PEER * len(self.peer_ids) + len(STAT_NAMES)
        self.struct = struct.Struct(f"<{self.n}d")
        self.size = self.struct.size

    def values(self, site: SiteVE, stats: Sequence[float]) -> list[float]:
        """The flat values of ``site`` after a tick (equal to ``SiteVE.snapshot()``'s)."""
        now = site.time_s
        v: list[float] = []
        _flatten(v, _SITE_KINDS, _SITE_GET(site))
        for j in self.peer_ids:
            ln = site.links[j]
            for get, kind in _PEER_GETS:
                val = get(site, ln, j, now)
                if kind == "vec":
                    v += val
                else:
                    v.append(float(val))
        v += stats
        return v

    def decode(self, data: bytes) -> tuple[SiteSnapshot, dict[str, float]]:
        """(snapshot, statistics by :data:`STAT_NAMES`) from one block's payload."""
        v = self.struct.unpack(data)
        fields, k = _unflatten(v, 0, _SITE_PLAN)
        peers = []
        for _ in self.peer_ids:
            pf, k = _unflatten(v, k, _PEER_PLAN)
            peers.append(PeerSnapshot(**pf))
        snap = SiteSnapshot(site_id=self.site_id, peers=tuple(peers), **fields)
        return snap, dict(zip(STAT_NAMES, v[k:]))


class SnapshotReader:
    """Read a running site's newest snapshot from any process, never blocking the loop.

    ``SnapshotReader(name, site_id, peer_ids)`` attaches to the loop's block (``name`` is
    ``SiteRuntime.snapshot_name``; ``peer_ids`` is ``session.peers(site_id)``);
    :meth:`read` returns ``(SiteSnapshot, stats)`` or ``None`` before the first tick.
    Close it when done; only the creator unlinks the block.
    """

    def __init__(self, name: str, site_id: int, peer_ids: Sequence[int]) -> None:
        self.layout = SnapshotLayout(site_id, peer_ids)
        self.block = SeqlockBlock(self.layout.size, name=name)

    def read(self) -> tuple[SiteSnapshot, dict[str, float]] | None:
        """The newest consistent snapshot and loop statistics, or ``None``."""
        data = self.block.read()
        return None if data is None else self.layout.decode(data)

    def close(self) -> None:
        """Detach from the block."""
        self.block.close()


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
        """The ring's name, for another process to attach with ``name=``."""
        return self.shm.name

    @staticmethod
    def columns_for(site_id: int) -> list[str]:
        """The trace columns of one site's rows."""
        return trace_columns([site_id])

    def append(self, values: Sequence[float]) -> None:
        """Write one row (the writer only)."""
        self.row.pack_into(self.buf, _SEQ.size + (self.count % self.capacity) * self.row.size,
                           *values)
        self.count += 1
        _SEQ.pack_into(self.buf, 0, self.count)

    def written(self) -> int:
        """Rows ever written."""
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
        """Detach; the creator also unlinks the ring."""
        self.buf = None
        _close(self.shm, self.owner)
