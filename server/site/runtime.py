"""``SiteRuntime``: the main process's handle on the haptic loop process.

Every other part of the site (REST API, device endpoint, peer bridge, viewer) goes
through this facade: it reads the newest snapshot from the seqlock block and posts
commands to the loop over the non-blocking message socket (:mod:`cohaptic.site.ipc`). No
method waits for the loop, so a slow client can never make the loop late; and nothing
here computes physics: the loop process owns the engine's :class:`SiteVE`.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import multiprocessing
import threading
import time
from pathlib import Path
from typing import Any, Callable

from ..engine.errors import CohapticError
from ..engine.packet import PACKET_SIZE
from ..engine.session import Session
from ..engine.environment import SiteSnapshot
from ..engine.vec import vec3
from . import ipc
from .recording_writer import RecordingDiskFull, RecordingWriteError, RecordingWriter
from .loop.haptic_loop import DEFAULT_SPIN_S, LoopConfig, run_loop

__all__ = ["SiteRuntime", "SiteRuntimeError", "Published", "MAX_RECORDING_S", "MAX_HAND_ABS_M",
           "RecordingDiskFull", "RecordingWriteError"]

log = logging.getLogger("cohaptic.site")

START_TIMEOUT_S = 20.0
STOP_TIMEOUT_S = 3.0
TRACE_DRAIN_S = 0.05
MAX_RECORDING_S = 600.0        # a recording stops growing after ten minutes
MAX_HAND_ABS_M = 1.0           # the viewer's hand must stay within a metre of the origin


Published = tuple[SiteSnapshot, dict[str, float]]    # one read of the block: snapshot, statistics


class SiteRuntimeError(CohapticError):
    """The loop process could not be started or commanded (message says why)."""


class SiteRuntime:
    """One site's loop process and the main-process view of it."""

    def __init__(self, session: Session, site_id: int, *, device: str = "ws",
                 realtime: bool = False, spin_s: float = DEFAULT_SPIN_S,
                 trace_capacity: int = 16384, device_config: Any = None) -> None:
        if site_id not in session.site_ids:
            raise SiteRuntimeError(f"site {site_id} is not in session {session.name!r} "
                                f"(sites {', '.join(map(str, session.site_ids))})")
        self.session = session
        self.site_id = site_id
        self.device = device
        self.realtime = realtime
        self.spin_s = spin_s
        self.device_config = device_config      # a serial device's DeviceConfig, or None
        self.rejected: collections.Counter = collections.Counter()
        self.layout = ipc.SnapshotLayout(site_id, session.peers(site_id))
        self._trace_capacity = trace_capacity
        self._block: ipc.SeqlockBlock | None = None
        self._trace: ipc.TraceRing | None = None
        self._channel: ipc.Channel | None = None
        self._process: Any = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._outgoing: Callable[[int, bytes], None] | None = None
        self._force_handler: Callable[[int, float, tuple[float, float, float]], None] | None = None
        self._last: Published | None = None
        self._facts: tuple[Session, str, dict[str, Any]] | None = None   # _session_facts
        self._serial_status: tuple[float, dict[str, Any]] | None = None   # (received, status)
        self.logs: collections.deque[str] = collections.deque(maxlen=50)
        # recording
        self._rec_path: Path | None = None
        self._rec_writer: RecordingWriter | None = None
        self._rec_pos = 0
        self._rec_lost = 0
        self._rec_lock = threading.Lock()

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        """Spawn the loop process and wait until it has published its first snapshot."""
        if self._process is not None:
            return
        self._loop = asyncio.get_running_loop()
        self._block = ipc.SeqlockBlock(self.layout.size)
        self._trace = ipc.TraceRing(self.site_id, self._trace_capacity)
        main_end, loop_end = ipc.channel_pair()
        self._channel = ipc.Channel(main_end)
        config = LoopConfig(session=self.session, site_id=self.site_id, device=self.device,
                            snapshot_name=self._block.name, trace_name=self._trace.name,
                            trace_capacity=self._trace_capacity, realtime=self.realtime,
                            spin_s=self.spin_s, device_config=self.device_config)
        ctx = multiprocessing.get_context("spawn")
        self._process = ctx.Process(target=run_loop, args=(config, loop_end),
                                    name=f"cohaptic-loop-{self.site_id}", daemon=True)
        self._process.start()
        self._loop.add_reader(self._channel.fileno(), self._on_readable)
        deadline = time.monotonic() + START_TIMEOUT_S
        try:
            while self._block.read() is None:
                if not self._process.is_alive():
                    raise SiteRuntimeError(f"the loop process exited at start (code {self._process.exitcode})")
                if time.monotonic() > deadline:
                    raise SiteRuntimeError(f"the loop process did not start within {START_TIMEOUT_S:g} s")
                await asyncio.sleep(0.01)
        except BaseException:
            await self.stop()           # a failed start frees its shared memory too
            raise
        finally:
            loop_end.close()            # the child holds its own copy now
        log.info("site %d: loop process %d running (device %s)", self.site_id,
                 self._process.pid, self.device)

    async def stop(self) -> None:
        """Ask the loop to quit, wait for it (terminate if it does not), free the IPC."""
        proc = self._process
        if proc is None:
            return
        if self._rec_path is not None:
            try:
                self.recording_stop()
            except Exception as exc:            # pragma: no cover - best effort at shutdown
                log.warning("site %d: recording lost at shutdown: %s", self.site_id, exc)
        if self._channel is not None:
            self._channel.post(ipc.Quit())
        deadline = time.monotonic() + STOP_TIMEOUT_S
        while proc.is_alive() and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        if proc.is_alive():
            log.warning("site %d: loop process did not quit; terminating it", self.site_id)
            proc.terminate()
            proc.join(2.0)
        if proc.is_alive():                 # never leave an orphan loop behind
            proc.kill()
            proc.join(2.0)
        if self._loop is not None and self._channel is not None:
            try:
                self._loop.remove_reader(self._channel.fileno())
            except (ValueError, OSError):
                pass
        for res in (self._channel, self._block, self._trace):
            if res is not None:
                res.close()
        self._channel = self._block = self._trace = None
        self._process = None

    @property
    def loop(self) -> asyncio.AbstractEventLoop | None:
        """The asyncio loop the site serves on (for threads that schedule work on it)."""
        return self._loop

    @property
    def loop_pid(self) -> int | None:
        """The loop process's pid, or None when it is not running."""
        return self._process.pid if self._process is not None else None

    @property
    def snapshot_name(self) -> str | None:
        """The loop's snapshot block in shared memory, for readers in other processes
        (the viewer process attaches to it); None while the loop is not running."""
        return self._block.name if self._block is not None else None

    @property
    def running(self) -> bool:
        """True while the loop process is alive."""
        return self._process is not None and self._process.is_alive()

    # ------------------------------------------------------------------ reads
    def published(self) -> Published | None:
        """The loop's newest (snapshot, statistics), read once from the block (None
        before the first). Never blocks. A document built from several of the methods
        below reads it once and passes it to each, rather than once per field."""
        return self._keep(self._block.read() if self._block is not None else None)

    async def read_published(self) -> Published | None:
        """:meth:`published` for the event loop: while the loop is mid-write it gives the
        event loop back (:meth:`SeqlockBlock.read_async`) instead of spinning on it."""
        return self._keep(await self._block.read_async() if self._block is not None else None)

    def _keep(self, data: bytes | None) -> Published | None:
        """Decode a fresh read of the block and keep it; the last one kept if none."""
        if data is not None:
            self._last = self.layout.decode(data)
        return self._last

    @property
    def fingerprint(self) -> str:
        """The session's fingerprint, computed once per :class:`Session` object: it hashes
        the session's JSON (about a tenth of ``GET /api/state``'s CPU per request), and a
        live change replaces the object, never mutates it."""
        return self._session_facts()[1]

    def session_document(self) -> dict[str, Any]:
        """``session.to_dict()``, built once per :class:`Session` object like
        :attr:`fingerprint`. Shared between requests: read it, never change it."""
        return self._session_facts()[2]

    def _session_facts(self) -> tuple[Session, str, dict[str, Any]]:
        facts, session = self._facts, self.session
        if facts is None or facts[0] is not session:
            facts = self._facts = (session, session.fingerprint(), session.to_dict())
        return facts

    def latest_snapshot(self, got: Published | None = None) -> SiteSnapshot | None:
        """The newest snapshot the loop published (None before the first). Never blocks."""
        got = got if got is not None else self.published()
        return got[0] if got is not None else None

    def loop_stats(self, got: Published | None = None) -> dict[str, Any]:
        """Timing of the loop: window of the last 1000 ticks, and since the start (of
        ``got``, one :meth:`published` read; read now without it)."""
        got = got if got is not None else self.published()
        if got is None:
            return {"running": False}
        snap, s = got
        return {
            "running": self.running,
            "ticks": snap.tick,
            "time_s": snap.time_s,
            "published_monotonic_s": s["wall_s"],   # when the loop published (CLOCK_MONOTONIC)
            "rate_hz": s["rate_hz"],
            "lateness_p50_ms": s["lateness_p50_ms"], "lateness_p99_ms": s["lateness_p99_ms"],
            "lateness_p999_ms": s["lateness_p999_ms"], "lateness_max_ms": s["lateness_max_ms"],
            "late_ticks": int(s["late_ticks"]),
            "total": {"p50_ms": s["total_p50_ms"], "p99_ms": s["total_p99_ms"],
                      "p999_ms": s["total_p999_ms"], "max_ms": s["total_max_ms"],
                      "late_ticks": int(s["total_late_ticks"]), "ticks": int(s["total_ticks"])},
            "step_p99_ms": s["step_p99_ms"],
            "resyncs": int(s["resyncs"]),
            "realtime": bool(s["realtime"]),
            "nice": int(s["nice"]),
            "ipc_dropped_by_loop": int(s["ipc_dropped"]),
            "ipc_dropped_by_main": self._channel.dropped if self._channel else 0,
            "loop_pid": self.loop_pid,
        }

    def device_status(self, got: Published | None = None) -> dict[str, Any]:
        """The device section of ``GET /api/state`` (attached, data age, force, clamps)."""
        got = got if got is not None else self.published()
        if got is None:
            return {"kind": self.device}
        _, s = got
        out = {
            "kind": self.device.partition(":")[0],
            "attached": bool(s["device_attached"]),
            "sample_age_s": s["device_age_s"] if s["device_age_s"] >= 0 else None,
            "force_scale": s["device_scale"],
            "max_force_n": s["device_max_force_n"],
            "force_n": [s["device_fx_n"], s["device_fy_n"], s["device_fz_n"]],
            "clamped_ticks": int(s["device_clamped"]),
            "samples": int(s["device_samples"]),
            "browser_hand": bool(s["browser_hand"]),
            "sim_scenario": int(s["sim_scenario"]),
        }
        return self._with_serial_status(out)

    def _with_serial_status(self, out: dict[str, Any]) -> dict[str, Any]:
        """A serial device's adapter status (sent by the loop at 10 Hz) merged in: the
        loop's own keys win (its sample age, force and limit are the ones it acts on);
        ``attached`` is the port's connection; ``status_age_s`` says how old it is."""
        got = self._serial_status
        if got is None:
            return out
        received_s, status = got
        for key, value in status.items():
            out.setdefault(key, value)
        out["attached"] = bool(status.get("connected"))
        out["status_age_s"] = time.monotonic() - received_s
        return out

    def loop_counters(self, got: Published | None = None) -> dict[str, int]:
        """The loop's input counters: peer packets taken or not newer, bad messages."""
        got = got if got is not None else self.published()
        if got is None:
            return {}
        s = got[1]
        return {k: int(s[k]) for k in ("peer_packets", "peer_not_newer", "ipc_bad", "session_errors",
                                       "peer_range", "recoveries", "order_resets")}

    # ------------------------------------------------------------------ to the loop
    def _send(self, msg: ipc.Message, what: str) -> bool:
        ch = self._channel
        if ch is None or not ch.post(msg):
            self.rejected[f"{what}:ipc_full"] += 1
            return False
        return True

    def deliver_peer_packet(self, data: bytes) -> None:
        """Post a peer packet to the loop. The bridge has checked it whole (format, finite
        numbers, sender, epoch, plausible ranges; refusals counted by reason) and the loop
        decodes it again at its process boundary, so only the size is checked here: a
        second full decode cost 16 µs of the event loop per packet on the bridge's path."""
        if len(data) != PACKET_SIZE:
            self.rejected["peer:size"] += 1
            return
        ch = self._channel                 # _send(ipc.PeerPacketIn(data)), without the message
        if ch is None or not ch.send(ipc.encode_peer_packet_in(data)):
            self.rejected["peer:ipc_full"] += 1

    def reset_peer_order(self, peer_id: int) -> None:
        """The bridge met a new instance of ``peer_id``: the loop takes its next packet
        whatever its sequence number (posted before that connection's packets)."""
        self._send(ipc.PeerRestarted(peer_id), "command")

    def set_outgoing_handler(self, handler: Callable[[int, bytes], None]) -> None:
        """Have ``handler(dest, packet_bytes)`` called for each packet the loop emits."""
        self._outgoing = handler

    def set_force_handler(self, handler: Callable[[int, float, tuple[float, float, float]], None] | None) -> None:
        """For ``/ws/device``: called with (echoed seq, echoed t_s, force) each tick."""
        self._force_handler = handler

    def set_prediction_horizon(self, peer_id: int, horizon_s: float) -> None:
        """Post the predictor's horizon for ``peer_id`` (eq 5.5); insane values are counted."""
        if not math.isfinite(horizon_s) or horizon_s < 0.0 or horizon_s > 10.0:
            self.rejected["api:horizon"] += 1
            return
        self._send(ipc.SetHorizon(peer_id, horizon_s), "command")

    def set_browser_hand(self, position_m: tuple[float, float, float] | None) -> None:
        """Post the viewer's hand (``None`` releases it); bad positions are counted."""
        if position_m is not None:
            if len(position_m) != 3 or not all(
                    isinstance(c, (int, float)) and math.isfinite(c) and abs(c) <= MAX_HAND_ABS_M
                    for c in position_m):
                self.rejected["api:browser_hand"] += 1
                return
        self._send(ipc.BrowserHand(None if position_m is None else vec3(position_m)), "command")

    def apply_session_change(self, new_session: Session) -> None:
        """Post an already validated scheme/gain change; the loop swaps it in."""
        self.session = new_session
        self._send(ipc.SessionChange(new_session), "command")

    # ---- websocket device
    def device_attached(self, max_force_n: float) -> None:
        """A websocket device attached with its force limit (N)."""
        self._send(ipc.DeviceLink(True, max_force_n), "device")

    def device_detached(self) -> None:
        """The websocket device went away: the loop forgets its samples."""
        self._send(ipc.DeviceLink(False, 0.0), "device")

    def deliver_device_sample(self, seq: int, t_s: float, position_m: Any,
                              velocity_m_per_s: Any | None) -> None:
        """Post one websocket device sample, stamped with its arrival time."""
        self._send(ipc.DeviceSample(seq, t_s, vec3(position_m),
                                     None if velocity_m_per_s is None else vec3(velocity_m_per_s),
                                     time.monotonic()), "device")

    # ------------------------------------------------------------------ from the loop
    def _on_readable(self) -> None:
        ch = self._channel
        if ch is None:
            return
        for _ in range(1000):
            msg = ch.recv()
            if msg is None:
                if ch.closed and self._loop is not None:
                    self._loop.remove_reader(ch.fileno())
                    if self._process is not None:
                        log.warning("site %d: the loop process closed its channel", self.site_id)
                return
            out = ipc.peer_packet_out_fields(msg)    # most messages: no generic decode
            if out is not None:
                if self._outgoing is not None:
                    try:
                        self._outgoing(out[0], out[1])
                    except Exception:      # a bridge bug must not stop the reader
                        log.exception("site %d: outgoing handler failed", self.site_id)
                continue
            try:
                m = ipc.decode(msg)
            except ipc.IpcError:
                self.rejected["loop:ipc_bad"] += 1
                continue
            match m:
                case ipc.PeerPacketOut(dest=dest, data=data):
                    if self._outgoing is not None:
                        try:
                            self._outgoing(dest, data)
                        except Exception:      # a bridge bug must not stop the reader
                            log.exception("site %d: outgoing handler failed", self.site_id)
                case ipc.DeviceForce(seq=seq, t_s=t_s, force_n=force):
                    if self._force_handler is not None:
                        self._force_handler(seq, t_s, force)
                case ipc.DeviceStatus(status=status):
                    self._serial_status = (time.monotonic(), status)
                case ipc.LogLine(text=text):
                    self.logs.append(text)
                    log.warning("site %d: %s", self.site_id, text)

    # ------------------------------------------------------------------ recording
    def recording_start(self, path: str) -> None:
        """Record this site's trace (``cohaptic.engine.trace`` format) until stopped.
        Thread-safe (the viewer calls it from its own threads)."""
        with self._rec_lock:
            if self._rec_path is not None:
                raise SiteRuntimeError(f"already recording to {self._rec_path}")
            if self._trace is None or self._loop is None:
                raise SiteRuntimeError("the site is not running")
            target = Path(path)
            if not target.parent.is_dir():
                raise SiteRuntimeError(f"directory {target.parent} does not exist")
            try:
                writer = RecordingWriter(target, ipc.TraceRing.columns_for(self.site_id),
                                         max_rows=int(MAX_RECORDING_S / self.session.control_period_s))
            except OSError as exc:
                raise SiteRuntimeError(f"cannot write {target}: {exc.strerror or exc}") from None
            self._rec_path, self._rec_writer = target, writer
            self._rec_lost = 0
            self._rec_pos = self._trace.written()
            self._send(ipc.RecordStart(), "command")
        self._loop.call_soon_threadsafe(self._loop.call_later, TRACE_DRAIN_S, self._drain_tick)

    def _drain_tick(self) -> None:
        """Every TRACE_DRAIN_S on the asyncio loop while recording: copy new rows out."""
        with self._rec_lock:
            if self._rec_path is None:
                return
            self._drain_trace()
        if self._loop is not None:
            self._loop.call_later(TRACE_DRAIN_S, self._drain_tick)

    def _drain_trace(self) -> None:
        if self._trace is None:
            return
        rows, self._rec_pos, lost = self._trace.read_since(self._rec_pos)
        self._rec_lost += lost
        if self._rec_writer is not None:
            self._rec_writer.put(rows)           # streamed to disk by its thread

    def recording_stop(self) -> dict[str, Any]:
        """Stop, finish the CSV (its writer thread has written all but the last rows),
        and say what was written (thread-safe). Raises :class:`RecordingDiskFull` when
        the disk filled up: the whole rows written before are kept."""
        with self._rec_lock:
            if self._rec_path is None or self._rec_writer is None:
                raise SiteRuntimeError("not recording")
            self._send(ipc.RecordStop(), "command")
            time.sleep(0.003)                   # the loop sees the stop on its next tick
            self._drain_trace()
            writer, lost = self._rec_writer, self._rec_lost
            self._rec_path, self._rec_writer = None, None
        columns = ipc.TraceRing.columns_for(self.site_id)
        try:
            done = writer.close()
        except RecordingWriteError as exc:
            exc.lost_rows += lost
            raise
        rows = int(done["rows"])
        return {"path": done["path"], "rows": rows, "lost_rows": lost + int(done["lost_rows"]),
                "duration_s": rows * self.session.control_period_s, "columns": columns}
