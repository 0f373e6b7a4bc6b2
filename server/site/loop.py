"""The haptic loop: one site's VE stepped at Tc on absolute deadlines, in its own process.

Why a process: a loop thread that shares the GIL with the web servers misses most of its
deadlines (measured for the issue), so the loop owns a process and talks to the main
process only through :mod:`cohaptic.site.ipc`, which never blocks it.

Each tick k (deadline ``t0 + k·Tc``; sleep until shortly before it, then spin; the spin
adapts to the p95 of the sleep's recent overshoot, at most ``spin_s``, so a quiet
machine does not burn a fifth of a core spinning):

1. drain the inbound messages without waiting (peer packets, device samples, commands);
2. set the HIP sample for tick k (websocket/serial device, viewer hand or simulated user)
   and step the engine once with the fixed Tc, whatever the wall-clock jitter: the
   engine's time is ``tick × Tc`` (Ch 3.3, Appendix A);
3. emit the packets due now and the device force (clamped to the device's limit and
   ramped to zero when its data is older than 20 ms), record a trace row if recording,
   and publish the snapshot + timing statistics in the seqlock block.

Lateness (wake time − deadline) is summarised per window of 1000 ticks and since the
start; the statistics are computed in the slack after a tick, never before its work.
A loop that was held up steps its missed ticks back to back (each counted late), so the
site's clock ``tick × Tc`` keeps to the wall clock its peers measure delays against; only
beyond :data:`RESYNC_S` behind (a suspended process) does it re-base its deadlines
instead, and count a resync.
"""

from __future__ import annotations

import ctypes
import dataclasses
import gc
import math
import os
import signal
import socket
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..devices.force_safety import clamp_force, stale_force_scale
from ..engine.errors import PacketError
from ..engine.packet import PeerPacket
from ..engine.scenarios import rest_position
from ..engine.session import Session
from ..engine.site import SiteVE
from ..engine.users import HandCommand, SimulatedHand
from . import ipc
from .sim_user import SimUser

__all__ = ["LoopConfig", "run_loop", "HapticLoop", "LatenessStats", "STALE_AFTER_S",
           "RAMP_S", "RESYNC_S", "DEFAULT_SPIN_S", "rest_position"]

STALE_AFTER_S = 0.020       # device data older than this: force ramps to zero ...
RAMP_S = 0.020              # ... over this long (cohaptic.devices.force_safety)
RESYNC_S = 1.0              # further behind than this: re-base the deadlines
DEFAULT_SPIN_S = 0.0002     # busy-wait at most the last 200 µs before a deadline
WINDOW_TICKS = 1000
LATE_S = 0.001              # a tick this late counts as late
_HIST_BIN_S = 1e-5          # since-start lateness histogram: 10 µs bins ...
_HIST_BINS = 5000           # ... up to 50 ms (then one overflow bin)
_MAX_MESSAGES_PER_TICK = 256
_STAT_INDEX = {name: k for k, name in enumerate(ipc.STAT_NAMES)}
_SPIN_STEP_S = 2e-6         # adaptive spin: quantile estimator step ...
_SPIN_MIN_S = 2e-5          # ... floor ...
_SPIN_MARGIN_S = 1e-5       # ... and margin over the p95 sleep overshoot
_VELOCITY_CUTOFF_HZ = 40.0  # low-pass of a differentiated device velocity
STATUS_EVERY_TICKS = 100    # a serial device's status() goes to the main process at 10 Hz


@dataclass(frozen=True)
class LoopConfig:
    """Everything the loop process needs (pickled to the spawned child)."""

    session: Session
    site_id: int
    device: str                  # "sim" | "ws" | "serial:PATH"
    snapshot_name: str
    trace_name: str
    trace_capacity: int
    realtime: bool = False
    spin_s: float = DEFAULT_SPIN_S
    device_config: Any = None    # serial: a DeviceConfig (--device-file); None: the defaults


# ---------------------------------------------------------------- timing statistics
class LatenessStats:
    """Per-window (sorted samples) and since-start (10 µs histogram) lateness summary.

    The since-start totals skip the first ``warmup_windows`` windows (process start-up:
    imports, page faults), so they describe the loop in its steady state.
    """

    def __init__(self, warmup_windows: int = 1) -> None:
        self.warmup_windows = warmup_windows
        self.windows = 0
        self.window = [0.0] * WINDOW_TICKS
        self.work = [0.0] * WINDOW_TICKS
        self.n = 0
        self.hist = np.zeros(_HIST_BINS + 1, dtype=np.int64)
        self.total_max_s = 0.0
        self.total_late = 0
        self.window_started = time.perf_counter()
        self.summary: dict[str, float] = {}

    def add(self, lateness_s: float, work_s: float) -> bool:
        """Record one tick; True when a window is complete (call :meth:`summarise`)."""
        self.window[self.n] = lateness_s
        self.work[self.n] = work_s
        self.n += 1
        if self.windows < self.warmup_windows:
            return self.n == WINDOW_TICKS
        b = int(lateness_s / _HIST_BIN_S)
        self.hist[b if 0 <= b < _HIST_BINS else (_HIST_BINS if b >= 0 else 0)] += 1
        if lateness_s > self.total_max_s:
            self.total_max_s = lateness_s
        if lateness_s > LATE_S:
            self.total_late += 1
        return self.n == WINDOW_TICKS

    def summarise(self, now: float) -> dict[str, float]:
        w = sorted(self.window)
        work = sorted(self.work)
        n = len(w)
        elapsed = now - self.window_started
        cum = np.cumsum(self.hist)
        total = int(cum[-1])
        self.windows += 1

        def q(p: float) -> float:
            if total == 0:
                return 0.0
            k = int(np.searchsorted(cum, p * total, side="left"))
            return (k + 1) * _HIST_BIN_S * 1e3     # upper edge of the bin, ms

        self.summary = {
            "rate_hz": n / elapsed if elapsed > 0 else 0.0,
            "late_ticks": float(sum(1 for x in w if x > LATE_S)),
            "lateness_p50_ms": w[n // 2] * 1e3,
            "lateness_p99_ms": w[min(n - 1, int(0.99 * n))] * 1e3,
            "lateness_p999_ms": w[min(n - 1, int(0.999 * n))] * 1e3,
            "lateness_max_ms": w[-1] * 1e3,
            "total_p50_ms": q(0.5), "total_p99_ms": q(0.99), "total_p999_ms": q(0.999),
            "total_max_ms": self.total_max_s * 1e3,
            "total_late_ticks": float(self.total_late),
            "total_ticks": float(total),
            "step_p99_ms": work[min(n - 1, int(0.99 * n))] * 1e3,
        }
        self.n = 0
        self.window_started = now
        return self.summary


# ---------------------------------------------------------------- the loop
class HapticLoop:
    """The loop's state and its tick; :meth:`run` is the process's main."""

    def __init__(self, config: LoopConfig, sock: socket.socket) -> None:
        self.config = config
        session = config.session
        self.dt = session.control_period_s
        self.channel = ipc.Channel(sock)
        self.mode = "serial" if config.device.startswith("serial:") else config.device
        self.sim: SimUser | None = SimUser(session, config.site_id) if self.mode == "sim" else None
        start = list(self.sim.position) if self.sim else list(rest_position(session, config.site_id))
        self.site = SiteVE(session, config.site_id, hip_pos=start)
        self.layout = ipc.SnapshotLayout(config.site_id, self.site.peer_ids)
        self.block = ipc.SeqlockBlock(self.layout.size, name=config.snapshot_name)
        self.trace = ipc.TraceRing(config.site_id, config.trace_capacity, name=config.trace_name)
        self.stats = LatenessStats()
        self.counters = {"peer_packets": 0, "peer_not_newer": 0, "ipc_bad": 0, "session_errors": 0,
                         "resyncs": 0, "device_samples": 0, "device_clamped": 0}
        self.realtime = False
        self.nice = os.getpriority(os.PRIO_PROCESS, 0)
        self._stats = [0.0] * len(ipc.STAT_NAMES)
        self.recording = False
        self.running = True
        # device state (websocket / serial)
        self.serial: Any = None
        self.device_attached = self.mode == "sim"
        self.device_max_force_n = session.site(config.site_id).max_force_n
        self.sample_seq = -1
        self.sample_t_s = 0.0
        self.sample_rx_s = -math.inf
        self.sample_pos = list(start)
        self.sample_vel = [0.0, 0.0, 0.0]
        self._prev_sample: tuple[float, list[float]] | None = None
        self.device_scale = 1.0
        self.device_force = [0.0, 0.0, 0.0]
        # the viewer's hand: a simulated hand whose intent is the gizmo
        self.browser_target: tuple[float, float, float] | None = None
        self.browser_hand: SimulatedHand | None = None
        self._prev_force = (0.0, 0.0, 0.0)

    # ---------------------------------------------------------- setup
    def setup_process(self) -> None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)      # the main process stops us
        signal.signal(signal.SIGTERM, self._on_term)
        _set_parent_death_signal()
        _set_timer_slack_ns(1)
        if self.config.realtime:
            self.realtime = _request_fifo(self.log)
        if self.mode == "serial":
            self._open_serial(self.config.device[len("serial:"):])
        gc.collect()
        gc.freeze()
        gc.disable()

    def _on_term(self, signum: int, frame: Any) -> None:
        self.running = False

    def _open_serial(self, path: str) -> None:
        try:
            from ..devices.device_config import DeviceConfig
            from ..devices.serial_device import SerialDevice
        except ImportError as exc:
            self.log(f"serial device support is missing ({exc}); running without a device")
            return
        given = self.config.device_config
        if given is None:
            cfg = DeviceConfig(max_force_n=self.device_max_force_n)
        else:       # the device's own limit, and the session's: the smaller holds
            cfg = dataclasses.replace(given, max_force_n=min(given.max_force_n, self.device_max_force_n))
        self.serial = SerialDevice(path, cfg).start()
        self.device_max_force_n = cfg.max_force_n
        self.log(f"serial device on {path} ({cfg.name}, {cfg.protocol} protocol, "
                 f"max {cfg.max_force_n:g} N): waiting for it to connect")

    def log(self, text: str) -> None:
        self.channel.post(ipc.LogLine(text))

    # ---------------------------------------------------------- inbound messages
    def drain(self) -> None:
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
                self._sample(msg.seq, msg.t_s, msg.position_m, msg.velocity_m_per_s,
                             msg.received_s)
            case ipc.SetHorizon(peer_id=j, horizon_s=h):
                if j in self.site.links:
                    self.site.set_prediction_horizon(j, h)
            case ipc.BrowserHand(position_m=target):
                self._browser(target)
            case ipc.DeviceLink(attached=attached, max_force_n=fmax):
                self.device_attached = attached
                self.device_max_force_n = min(fmax, self.config.session.site(self.config.site_id).max_force_n)
                self.sample_rx_s = -math.inf
                self._prev_sample = None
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

    def _sample(self, seq: int, t_s: float, pos: tuple, vel: tuple | None, rx_s: float) -> None:
        if seq <= self.sample_seq and self.sample_rx_s > -math.inf:
            return                                   # older than what we hold
        if vel is None:
            vel = self._differentiate(t_s, pos)
        else:
            self._prev_sample = (t_s, list(pos))
        self.sample_seq, self.sample_t_s, self.sample_rx_s = seq, t_s, rx_s
        self.sample_pos[:] = pos
        self.sample_vel[:] = vel
        self.counters["device_samples"] += 1

    def _differentiate(self, t_s: float, pos: tuple) -> list[float]:
        """Backward difference between samples (device time), first-order low-pass."""
        prev = self._prev_sample
        self._prev_sample = (t_s, list(pos))
        if prev is None or t_s <= prev[0]:
            return list(self.sample_vel) if prev is not None else [0.0, 0.0, 0.0]
        h = t_s - prev[0]
        alpha = 1.0 - math.exp(-2.0 * math.pi * _VELOCITY_CUTOFF_HZ * h)
        v = self.sample_vel
        return [v[a] + alpha * ((pos[a] - prev[1][a]) / h - v[a]) for a in range(3)]

    def _browser(self, target: tuple[float, float, float] | None) -> None:
        self.browser_target = target
        if target is None:
            self.browser_hand = None
        elif self.browser_hand is None:
            self.browser_hand = SimulatedHand(
                mass_kg=self.config.session.site(self.config.site_id).hand_mass_kg,
                position_m=self.site.hip_pos, control_period_s=self.dt)

    # ---------------------------------------------------------- the tick
    def hip_source(self, now: float) -> str:
        """Who drives the HIP this tick: a device with fresh data, else the viewer's hand,
        else the simulated user, else the last sample (held)."""
        if self.mode == "serial" and self.serial is not None:
            s = self.serial.latest()
            if s is not None:
                if s.seq != self.sample_seq:
                    self.sample_seq, self.sample_rx_s = s.seq, s.received_s
                    self.sample_pos[:] = s.position_m
                    self.sample_vel[:] = s.velocity_m_per_s
                    self.counters["device_samples"] += 1
                if time.monotonic() - s.received_s <= STALE_AFTER_S:
                    return "device"
        elif self.mode == "ws" and self.device_attached and now - self.sample_rx_s <= STALE_AFTER_S:
            return "device"
        if self.browser_hand is not None:
            return "browser"
        if self.sim is not None:
            return "sim"
        return "hold"

    def tick(self) -> None:
        site = self.site
        now = time.monotonic()
        src = self.hip_source(now)
        if src == "device":
            site.set_hip(self.sample_pos, self.sample_vel)
        elif src == "browser":
            assert self.browser_hand is not None
            site.set_hip(self.browser_hand.position, self.browser_hand.velocity)
        elif src == "sim":
            assert self.sim is not None
            site.set_hip(self.sim.position, self.sim.velocity)
        else:
            site.set_hip(self.sample_pos, (0.0, 0.0, 0.0))
        ch = self.channel
        for dest, pkt in site.step():
            ch.post(ipc.PeerPacketOut(dest, pkt.to_bytes()))
        f = site.user_force
        if self.sim is not None:
            self.sim.step(self._prev_force if src == "sim" else (0.0, 0.0, 0.0), self._shared_box())
        if self.browser_hand is not None and self.browser_target is not None:
            self.browser_hand.step(HandCommand(self.browser_target),
                                   self._prev_force if src == "browser" else (0.0, 0.0, 0.0))
        self._prev_force = (f[0], f[1], f[2])
        self._device_output(now)
        if self.recording:
            row = [site.time_s]
            row += site.box_pos
            row += site.hip_pos
            row += site.user_force
            row += (1.0 if site.contact else 0.0, 1.0 if site.wall_contact else 0.0)
            self.trace.append(row)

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

    def _device_output(self, now: float) -> None:
        """The force for a real device: clamp to its limit, ramp out on stale data."""
        if self.mode == "sim":
            self.device_force[:] = self.site.user_force
            self.device_scale = 1.0
            return
        if self.mode == "serial":
            if self.serial is not None:
                self.serial.command_force(self.site.user_force)
            age = time.monotonic() - self.sample_rx_s
        else:
            if not self.device_attached or self.sample_seq < 0:
                return
            age = now - self.sample_rx_s
        uf = self.site.user_force
        if math.sqrt(uf[0] * uf[0] + uf[1] * uf[1] + uf[2] * uf[2]) > self.device_max_force_n:
            self.counters["device_clamped"] += 1
        scale = stale_force_scale(age, stale_after_s=STALE_AFTER_S, ramp_s=RAMP_S)
        fx, fy, fz = clamp_force(uf, self.device_max_force_n)
        f = (fx * scale, fy * scale, fz * scale)       # = safe_force(...), keeping the scale
        self.device_scale = scale
        self.device_force[:] = f
        if self.mode == "ws":
            self.channel.post(ipc.DeviceForce(self.sample_seq, self.sample_t_s, f))

    def stat_values(self, now_wall: float) -> list[float]:
        """The loop's statistics in :data:`ipc.STAT_NAMES` order: the window summary is
        copied in once per window (:meth:`_summary_to_stats`), the rest every tick, by
        index into one preallocated list."""
        v, c, i = self._stats, self.counters, _STAT_INDEX
        age = time.monotonic() - self.sample_rx_s
        v[i["wall_s"]] = now_wall
        v[i["resyncs"]] = c["resyncs"]
        v[i["device_attached"]] = float(self.device_attached)
        v[i["device_age_s"]] = age if age < math.inf else -1.0
        v[i["device_scale"]] = self.device_scale
        v[i["device_max_force_n"]] = self.device_max_force_n
        f = self.device_force
        v[i["device_fx_n"]], v[i["device_fy_n"]], v[i["device_fz_n"]] = f[0], f[1], f[2]
        v[i["device_clamped"]] = c["device_clamped"]
        v[i["device_samples"]] = c["device_samples"]
        v[i["peer_packets"]] = c["peer_packets"]
        v[i["peer_not_newer"]] = c["peer_not_newer"]
        v[i["ipc_dropped"]] = self.channel.dropped
        v[i["ipc_bad"]] = c["ipc_bad"]
        v[i["session_errors"]] = c["session_errors"]
        v[i["recording"]] = float(self.recording)
        v[i["browser_hand"]] = float(self.browser_hand is not None)
        v[i["sim_scenario"]] = self.sim.index if self.sim is not None else -1.0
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
        values = self.layout.values(self.site, self.stat_values(now_wall))
        self.block.write(self.layout.struct.pack_into, *values)

    def run(self) -> None:
        """Absolute deadlines at Tc: sleep, spin the last ``spin_s``, tick, publish."""
        dt, spin_max = self.dt, self.config.spin_s
        spin = q95 = spin_max
        clock, sleep = time.perf_counter, time.sleep
        self._summary_to_stats()
        self.publish(clock())
        t0 = clock() + dt
        k = 0
        parent = os.getppid()
        self.stats.window_started = t0
        while self.running:
            deadline = t0 + k * dt
            wait = deadline - clock()
            if wait > spin:
                sleep(wait - spin)
                # running p95 of the sleep's overshoot (a stochastic quantile estimate):
                # spin just that long, so a quiet machine spins little and a busy one
                # up to spin_s
                over = clock() - (deadline - spin)
                q95 += _SPIN_STEP_S * (0.95 if over > q95 else -0.05)
                q95 = min(spin_max, max(_SPIN_MIN_S, q95))
                spin = min(spin_max, q95 + _SPIN_MARGIN_S)
            while clock() < deadline:
                pass
            woke = clock()
            late = woke - deadline
            if late > RESYNC_S:
                self.counters["resyncs"] += 1
                t0 = woke - k * dt
            self.drain()
            self.tick()
            self.publish(woke)
            work = clock() - woke
            k += 1
            if self.serial is not None and k % STATUS_EVERY_TICKS == 0:
                self.send_device_status()      # in the slack after the tick, never before it
            if self.stats.add(late, work):
                self.stats.summarise(clock())
                self._summary_to_stats()
                gc.collect(0)
                if os.getppid() != parent:
                    self.running = False
        self.shutdown()

    def shutdown(self) -> None:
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


# ---------------------------------------------------------------- OS helpers
def _libc() -> Any:
    try:
        return ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None


def _set_parent_death_signal() -> None:
    """Linux: SIGTERM this process when its parent dies, so no loop is orphaned."""
    libc = _libc()
    if libc is not None:
        try:
            libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)      # PR_SET_PDEATHSIG
        except Exception:
            pass


def _set_timer_slack_ns(ns: int) -> None:
    """Linux: shrink the timer slack (default 50 µs) so sleeps end closer to the deadline."""
    libc = _libc()
    if libc is not None:
        try:
            libc.prctl(29, ns, 0, 0, 0)                       # PR_SET_TIMERSLACK
        except Exception:
            pass


def _request_fifo(log: Any) -> bool:
    """``--realtime``: SCHED_FIFO at priority 50 if permitted; say clearly when not."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
    except (PermissionError, OSError, AttributeError) as exc:
        log(f"realtime: SCHED_FIFO refused ({exc}); running with the normal scheduler "
            "(grant CAP_SYS_NICE or an rtprio limit to enable it)")
        return False
    log("realtime: running under SCHED_FIFO priority 50")
    return True
