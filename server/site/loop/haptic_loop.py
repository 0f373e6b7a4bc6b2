"""The haptic loop: one site's VE stepped at Tc on absolute deadlines, in its own process.

Each tick: drain the inbound messages without waiting (:mod:`.ipc`); set the HIP sample
(:mod:`.hip_input`: device, browser hand, simulated user or hold) and step the engine once
with the fixed Tc, whatever the wall-clock jitter (the engine's time is ``tick × Tc``,
Ch 3.3, Appendix A); emit the packets due and the device force, record a trace row if
recording, and every :data:`PUBLISH_EVERY_TICKS` ticks publish the snapshot and timing
statistics (:mod:`.shm`). The deadlines and
statistics are :mod:`.clock`'s. Why a process, and the measured timing: ``docs/site.md``.
"""

from __future__ import annotations

import gc
import os
import signal
import socket
import time
from dataclasses import dataclass
from typing import Any

from ...devices.force_safety import RAMP_S, STALE_AFTER_S
from ...engine.errors import PacketError
from ...engine.limits import clamp_packet
from ...engine.packet import PeerPacket
from ...engine.session import Session
from ...engine.environment import SiteVE
from ...engine.trace import trace_row
from .. import ipc
from .hip_input import HipInput
from ..scheduling import prioritise_loop, set_parent_death_signal
from .clock import DEFAULT_SPIN_S, RESYNC_S, Deadlines, LatenessStats, loop_phase_s

__all__ = ["LoopConfig", "run_loop", "HapticLoop", "LatenessStats", "STALE_AFTER_S",
           "RAMP_S", "RESYNC_S", "DEFAULT_SPIN_S"]

_MAX_MESSAGES_PER_TICK = 256
_STAT_INDEX = {name: k for k, name in enumerate(ipc.STAT_NAMES)}
STATUS_EVERY_TICKS = 100    # a serial device's status() goes to the main process at 10 Hz
PUBLISH_EVERY_TICKS = 4     # the snapshot at 250 Hz, 5x the viewer's 50 Hz: writing it every
                            # tick was a third of the loop's work, and CPU a loop uses is
                            # lateness on a contended machine (the scheduler favours the idle)


@dataclass(frozen=True)
class LoopConfig:
    """Everything the loop process needs (pickled to the spawned child)."""

    session: Session
    site_id: int
    device: str                  # "sim" | "ws" | "KIND:TARGET" (cohaptic.devices.registry)
    snapshot_name: str
    trace_name: str
    trace_capacity: int
    realtime: bool = False
    spin_s: float = DEFAULT_SPIN_S
    device_config: Any = None    # hardware: a DeviceConfig (--device-file); None: the kind's default


# ---------------------------------------------------------------- the loop
class HapticLoop:
    """The loop's state and its tick; :meth:`run` is the process's main."""

    def __init__(self, config: LoopConfig, sock: socket.socket) -> None:
        self.config = config
        session = config.session
        self.dt = session.control_period_s
        self.channel = ipc.Channel(sock)
        self.mode = config.device if config.device in ("sim", "ws") else "hardware"
        self.hip = HipInput(session, config.site_id, self.mode)
        self.site = SiteVE(session, config.site_id, hip_pos=self.hip.start)
        self.layout = ipc.SnapshotLayout(config.site_id, self.site.peer_ids)
        self.block = ipc.SeqlockBlock(self.layout.size, name=config.snapshot_name)
        self.trace = ipc.TraceRing(config.site_id, config.trace_capacity, name=config.trace_name)
        self.stats = LatenessStats()
        self.counters = {"peer_packets": 0, "peer_not_newer": 0, "ipc_bad": 0, "session_errors": 0,
                         "resyncs": 0}
        self.realtime = False
        self.nice = os.getpriority(os.PRIO_PROCESS, 0)
        self._stats = [0.0] * len(ipc.STAT_NAMES)
        self.recording = False
        self.running = True
        self.serial: Any = None      # the hardware device adapter, once opened

    # ---------------------------------------------------------- setup
    def setup_process(self) -> None:
        """In the spawned process: signals, the loop's priority (:func:`prioritise_loop`:
        timer slack, nice, fair slice, SCHED_FIFO if asked) before any thread starts
        (nice is per thread), the device, then a frozen, disabled garbage collector (no
        collection pauses in a tick)."""
        signal.signal(signal.SIGINT, signal.SIG_IGN)      # the main process stops us
        signal.signal(signal.SIGTERM, self._on_term)
        set_parent_death_signal()
        self.realtime = prioritise_loop(self.config.realtime, self.log)
        self.nice = os.getpriority(os.PRIO_PROCESS, 0)
        if self.mode == "hardware":
            self._open_device(self.config.device)
        gc.collect()
        gc.freeze()
        gc.disable()

    def _on_term(self, signum: int, frame: Any) -> None:
        self.running = False

    def _open_device(self, device: str) -> None:
        """The hardware adapter for ``--device KIND:TARGET`` (:mod:`cohaptic.devices.registry`),
        with the device file's mapping or the kind's default onto the rest position, and
        the smaller of the device's and the session's force limit."""
        from ...devices.adapter import MissingDeviceSupport
        from ...devices.registry import effective_config, make_adapter, parse_device_spec
        from ...engine.scenarios import rest_position

        spec = parse_device_spec(device)
        cfg = effective_config(spec.kind, self.config.device_config,
                               rest_position(self.config.session, self.config.site_id),
                               self.hip.session_max_force_n)
        try:
            adapter = make_adapter(spec, cfg)
        except MissingDeviceSupport as exc:
            self.log(f"{exc}; running without a device")
            return
        self.serial = adapter.start()
        self.hip.attach_hardware(self.serial, cfg.max_force_n)
        wire = f", {cfg.protocol} protocol" if spec.kind == "serial" else ""
        self.log(f"{spec.kind} device on {spec.target or 'the first one found'} ({cfg.name}{wire}, "
                 f"max {cfg.max_force_n:g} N): waiting for it to connect")

    def log(self, text: str) -> None:
        """A line for the site's log (sent to the main process; dropped if it is full)."""
        self.channel.post(ipc.LogLine(text))

    # ---------------------------------------------------------- inbound messages
    def drain(self) -> None:
        """Handle what is waiting (at most a bounded number per tick), never waiting."""
        ch = self.channel
        for _ in range(_MAX_MESSAGES_PER_TICK):
            msg = ch.recv()
            if msg is None:
                if ch.closed:                 # the main process is gone: stop with it
                    self.running = False
                return
            try:
                self.handle(msg)
            except Exception as exc:          # bad input never kills the loop
                self.counters["ipc_bad"] += 1
                self.log(f"loop: dropped a {chr(msg[0]) if msg else '?'} message: {exc!r}")

    def handle(self, raw: bytes) -> None:
        """Act on one inbound message; an undecodable one is counted in ``ipc_bad``."""
        try:
            msg = ipc.decode(raw)
        except ipc.IpcError:
            self.counters["ipc_bad"] += 1
            return
        match msg:
            case ipc.PeerPacketIn(data=data):
                try:
                    pkt = PeerPacket.from_bytes(data)
                except PacketError:
                    self.counters["ipc_bad"] += 1
                    return
                self.counters["peer_packets"] += 1
                if not self.site.receive(pkt):
                    self.counters["peer_not_newer"] += 1
            case ipc.DeviceSample():
                self.hip.on_sample(msg.seq, msg.t_s, msg.position_m, msg.velocity_m_per_s,
                                   msg.received_s)
            case ipc.PeerRestarted(peer_id=j):
                self.site.reset_peer_order(j)
            case ipc.SetHorizon(peer_id=j, horizon_s=h):
                if j in self.site.links:
                    self.site.set_prediction_horizon(j, h)
            case ipc.BrowserHand(position_m=target):
                self.hip.on_browser(target, self.site.hip_pos)
            case ipc.DeviceLink(attached=attached, max_force_n=fmax):
                self.hip.on_device_link(attached, fmax)
            case ipc.SessionChange(session=new):
                try:
                    self.site.apply_session(new)
                except ValueError as exc:
                    self.counters["session_errors"] += 1
                    self.log(f"loop: session change refused by the engine: {exc}")
                else:
                    self.log(f"loop: session applied (scheme {new.scheme}, fingerprint {new.fingerprint()})")
            case ipc.RecordStart():
                self.recording = True
            case ipc.RecordStop():
                self.recording = False
            case ipc.Quit():
                self.running = False
            case _:                                   # a loop -> main message sent the wrong way
                self.counters["ipc_bad"] += 1

    # ---------------------------------------------------------- the tick
    def tick(self) -> None:
        """One control period: HIP in, engine step, packets and device force out."""
        site, hip = self.site, self.hip
        now = time.monotonic()
        src = hip.source(now)
        hip.set_hip(site, src)
        ch = self.channel
        for dest, pkt in site.step():       # inside what the peers take (limits.clamp_packet)
            ch.post(ipc.PeerPacketOut(dest, clamp_packet(pkt, site.limits).to_bytes()))
        hip.advance(src, site.user_force, site.time_s, self._shared_box())
        f = hip.device_output(site.user_force, now)
        if f is not None:
            ch.post(ipc.DeviceForce(hip.sample_seq, hip.sample_t_s, f))
        if self.recording:
            self.trace.append(trace_row(site.time_s, (site,)))

    def _shared_box(self) -> list[float]:
        """Where the users' next scenario is anchored: the mean of this copy and the
        copies the live peers last sent, so every site's simulated user anchors on
        (nearly) one position even while the copies still disagree."""
        site = self.site
        acc, n = list(site.box_pos), 1
        for ln in site.links.values():
            if ln.weight >= 0.5:
                cp = ln.copy_pos
                acc[0] += cp[0]
                acc[1] += cp[1]
                acc[2] += cp[2]
                n += 1
        return [acc[0] / n, acc[1] / n, acc[2] / n]

    def stat_values(self, now_wall: float) -> list[float]:
        """The loop's statistics in :data:`ipc.STAT_NAMES` order: the window summary is
        copied in once per window (:meth:`_summary_to_stats`), the rest every tick, by
        index into one preallocated list."""
        v, c, i, hip = self._stats, self.counters, _STAT_INDEX, self.hip
        v[i["wall_s"]] = now_wall
        v[i["resyncs"]] = c["resyncs"]
        v[i["device_attached"]] = float(hip.device_attached)
        v[i["device_age_s"]] = hip.sample_age_s()
        v[i["device_scale"]] = hip.device_scale
        v[i["device_max_force_n"]] = hip.device_max_force_n
        f = hip.device_force
        v[i["device_fx_n"]], v[i["device_fy_n"]], v[i["device_fz_n"]] = f[0], f[1], f[2]
        v[i["device_clamped"]] = hip.clamped
        v[i["device_samples"]] = hip.samples
        v[i["peer_packets"]] = c["peer_packets"]
        v[i["peer_not_newer"]] = c["peer_not_newer"]
        v[i["ipc_dropped"]] = self.channel.dropped
        v[i["ipc_bad"]] = c["ipc_bad"]
        v[i["session_errors"]] = c["session_errors"]
        v[i["recording"]] = float(self.recording)
        v[i["browser_hand"]] = float(hip.browser_hand is not None)
        v[i["sim_scenario"]] = hip.sim.index if hip.sim is not None else -1.0
        site = self.site                       # the engine's safety counters (limits, recovery)
        v[i["peer_range"]] = site.range_rejections
        v[i["recoveries"]] = site.recoveries
        v[i["order_resets"]] = sum(ln.order_resets for ln in site.links.values())
        return v

    def send_device_status(self) -> None:
        """The serial adapter's :meth:`status` (connection, port, protocol, rx rate,
        rejections by reason) to the main process; dropped and counted if the socket is
        full, like every loop message."""
        try:
            msg = ipc.encode(ipc.DeviceStatus(self.serial.status()))
        except Exception as exc:          # a status bug must not stop the loop
            self.counters["ipc_bad"] += 1
            self.log(f"loop: serial status not sent: {exc!r}")
            return
        self.channel.send(msg)

    def _summary_to_stats(self) -> None:
        v = self._stats
        for name, value in self.stats.summary.items():
            k = _STAT_INDEX.get(name)
            if k is not None:
                v[k] = float(value)
        v[_STAT_INDEX["realtime"]] = float(self.realtime)
        v[_STAT_INDEX["nice"]] = float(self.nice)

    def publish(self, now_wall: float) -> None:
        """Write the snapshot and statistics into the seqlock block (never waits)."""
        values = self.layout.values(self.site, self.stat_values(now_wall))
        self.block.write(self.layout.struct.pack_into, *values)

    def run(self) -> None:
        """Absolute deadlines at Tc (:class:`~.clock.Deadlines`) in this site's phase slot
        (:func:`~.clock.loop_phase_s`): wait, drain, tick, publish; the statistics and
        the device status in the slack after the tick."""
        clock = time.perf_counter
        self._summary_to_stats()
        self.publish(clock())
        deadlines = Deadlines(self.dt, self.config.spin_s, clock,
                              phase_s=loop_phase_s(self.config.site_id, self.dt))
        parent = os.getppid()
        self.stats.window_started = deadlines.t0
        while self.running:
            woke, late = deadlines.wait()
            self.counters["resyncs"] = deadlines.resyncs
            self.drain()
            self.tick()
            if deadlines.k % PUBLISH_EVERY_TICKS == 0:
                self.publish(woke)
            work = clock() - woke
            if self.serial is not None and deadlines.k % STATUS_EVERY_TICKS == 0:
                self.send_device_status()      # in the slack after the tick, never before it
            if self.stats.add(late, work):
                self.stats.summarise(clock())
                self._summary_to_stats()
                gc.collect(0)
                if os.getppid() != parent:
                    self.running = False
        self.shutdown()

    def shutdown(self) -> None:
        """Stop the device, publish a last time, release the shared memory and socket."""
        if self.serial is not None:
            self.serial.stop()
        self.publish(time.perf_counter())
        self.block.close()
        self.trace.close()
        self.channel.close()


def run_loop(config: LoopConfig, sock: socket.socket) -> None:
    """Process entry point (``multiprocessing`` spawn target)."""
    loop = HapticLoop(config, sock)
    loop.setup_process()
    loop.run()
