"""A Haply 2DIY board in software, on a real pseudo-terminal, with a hand on its linkage.

It speaks the board protocol exactly as ``HaplyHAPI``'s ``Board.transmit``/``receive``
write and read it (type 0 reset, type 1 wiring, type 2 torques answered by the encoder
angles; little-endian float32s, port order; the byte layout is in ``docs/devices.md``).
A simulated hand (the engine's hand model, VE frame, mapped by the device file) holds
the handle: its position gives the encoder angles through the pantograph's inverse
kinematics, quantised to whole counts; the torques act back on it as the end-effector
force ``f = (∂θ/∂p)ᵀ τ`` from our own kinematics, not the library's. Watchdog: 50 ms.
"""

from __future__ import annotations

import math
import os
import select
import struct
import time
from dataclasses import dataclass, field

from cohaptic.devices.device_config import DeviceConfig
from cohaptic.devices.force_safety import clamp_force
from cohaptic.engine.users import Behaviour, SimulatedHand, hold

from .pty_device import PtyDevice

__all__ = ["HaplyBoardEmulator", "BoardStats", "pantograph_ik", "pantograph_fk", "joint_force",
           "LINK_PROXIMAL_M", "LINK_DISTAL_M"]

LINK_PROXIMAL_M = 0.07                  # the 2DIY's arm lengths (Haply's Pantograph defaults)
LINK_DISTAL_M = 0.09
_F32 = struct.Struct("<f")


def pantograph_ik(x: float, y: float, d_m: float = 0.0) -> tuple[float, float]:
    """Arm angles (radians) that put the end effector at (x, y): left arm on (0, 0),
    right arm on (d, 0), elbows out (the 2DIY's working branch)."""
    l, big_l = LINK_PROXIMAL_M, LINK_DISTAL_M

    def arm(bx: float, sign: float) -> float:
        rx, ry = x - bx, y
        rho = math.hypot(rx, ry)
        c = (l * l + rho * rho - big_l * big_l) / (2.0 * l * rho)
        if not -1.0 <= c <= 1.0:
            raise ValueError(f"({x:.4f}, {y:.4f}) m is outside the pantograph's reach")
        return math.atan2(ry, rx) + sign * math.acos(c)

    return arm(0.0, 1.0), arm(d_m, -1.0)


def pantograph_fk(th1: float, th2: float, d_m: float = 0.0) -> tuple[float, float]:
    """End effector from the arm angles (radians): the distal circles' intersection on
    the far side of the elbows (inverse of :func:`pantograph_ik`)."""
    l, big_l = LINK_PROXIMAL_M, LINK_DISTAL_M
    ax, ay = l * math.cos(th1), l * math.sin(th1)
    bx, by = d_m + l * math.cos(th2), l * math.sin(th2)
    hx, hy = bx - ax, by - ay
    h = math.hypot(hx, hy)
    a = h / 2.0
    k = math.sqrt(max(0.0, big_l * big_l - a * a))
    mx, my = ax + hx / 2.0, ay + hy / 2.0
    return mx - k * hy / h, my + k * hx / h


def joint_force(x: float, y: float, tau1: float, tau2: float, d_m: float = 0.0,
                h_m: float = 1e-6) -> tuple[float, float]:
    """End-effector force of joint torques: ``f = (∂θ/∂p)ᵀ τ`` (virtual work), with the
    derivative of the inverse kinematics by central differences."""
    t_xp, t_xm = pantograph_ik(x + h_m, y, d_m), pantograph_ik(x - h_m, y, d_m)
    t_yp, t_ym = pantograph_ik(x, y + h_m, d_m), pantograph_ik(x, y - h_m, d_m)
    d1x, d2x = (t_xp[0] - t_xm[0]) / (2 * h_m), (t_xp[1] - t_xm[1]) / (2 * h_m)
    d1y, d2y = (t_yp[0] - t_ym[0]) / (2 * h_m), (t_yp[1] - t_ym[1]) / (2 * h_m)
    return d1x * tau1 + d2x * tau2, d1y * tau1 + d2y * tau2


@dataclass
class BoardStats:
    resets: int = 0
    parameter_sets: int = 0
    requests: int = 0                  # torque messages (each answered with a reading)
    replies: int = 0
    bad_bytes: int = 0
    out_of_reach: int = 0              # ticks the simulated hand was beyond the linkage's reach
    watchdog_zeroed: int = 0
    max_force_n: float = 0.0           # largest end-effector force the torques asked for
    reply_to_torque_s: list[float] = field(default_factory=list)   # reading sent -> next torques


@dataclass
class _Wiring:
    device_id: int = 0
    motor_ports: tuple[int, ...] = ()          # port numbers (1..4) with a motor, in port order
    encoder_ports: tuple[int, ...] = ()
    offsets_deg: tuple[float, ...] = ()
    resolutions: tuple[float, ...] = ()
    pwms: int = 0
    sensors: int = 0


def _ports(mask: int) -> tuple[int, ...]:
    return tuple(p + 1 for p in range(4) if mask & (1 << p))


class HaplyBoardEmulator(PtyDevice):
    """A 2DIY board on a pty; ``path`` is what the host opens (``link`` if given)."""

    thread_name = "2diy"

    # The 2DIY's wiring: the left arm (θ1, on the origin) is on port 2, the right arm on port 1.
    ARM_OF_PORT = {2: 0, 1: 1}

    def __init__(self, *, config: DeviceConfig | None = None, behaviour: Behaviour | None = None,
                 hand: SimulatedHand | None = None, link: str | None = None, rate_hz: float = 1000.0,
                 watchdog_s: float = 0.05, pantograph_d_m: float = 0.0,
                 record_latency: bool = False, probe_mod: int | None = None) -> None:
        self.config = config or DeviceConfig()
        self.rate_hz = rate_hz
        self.hand = hand or SimulatedHand(position_m=(0.0, 0.0, 0.0), control_period_s=1.0 / rate_hz)
        self.behaviour = behaviour or hold(self.hand.position)
        self.watchdog_s = watchdog_s
        self.d_m = pantograph_d_m
        self.record_latency = record_latency
        self.probe_mod = probe_mod
        self._reply_times: dict[int, float] = {}
        self.stats = BoardStats()
        self.wiring: _Wiring | None = None
        self.torques_n_m = [0.0, 0.0]           # per arm (θ1, θ2)
        self.force_n: tuple[float, float, float] = (0.0, 0.0, 0.0)   # VE newtons on the hand
        self._buf = bytearray()
        self._last_th = pantograph_ik(0.0, 0.1, pantograph_d_m)
        self._last_torque_s = -math.inf
        self._last_reply_s: float | None = None
        self._open_pty(link)

    # ------------------------------------------------------------------ kinematics
    def device_xy(self) -> tuple[float, float]:
        d = self.config.to_device(self.hand.position)
        return d[0], d[1]

    def angles_deg(self) -> tuple[float, float]:
        """Encoder angles as the board reports them: quantised to whole counts. A hand
        pulled beyond the linkage's reach leaves the handle where it last was."""
        try:
            th = pantograph_ik(*self.device_xy(), self.d_m)
        except ValueError:
            self.stats.out_of_reach += 1
            th = self._last_th
        self._last_th = th
        out = []
        w = self.wiring
        for arm in (0, 1):
            deg = math.degrees(th[arm])
            if w is not None and w.encoder_ports:
                k = [self.ARM_OF_PORT.get(p) for p in w.encoder_ports].index(arm)
                off, res = w.offsets_deg[k], w.resolutions[k]
                step = 360.0 / res
                deg = off + round(((deg - off + 180.0) % 360.0 - 180.0) / step) * step
            out.append(deg)
        return out[0], out[1]

    # ------------------------------------------------------------------ the board loop
    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        t0 = time.monotonic()
        next_t = t0 + period
        while not self._stop.is_set():
            wait = max(0.0, next_t - time.monotonic())
            try:
                ready, _, _ = select.select([self._master], [], [], wait)
            except (OSError, ValueError):
                return
            now = time.monotonic()
            if ready:
                self._read(now)
            if now >= next_t:
                next_t += period
                if now - next_t > 0.1:
                    next_t = now + period
                self._physics(now - t0, period, now)

    def _physics(self, t_s: float, dt_s: float, now: float) -> None:
        if now - self._last_torque_s > self.watchdog_s and any(self.torques_n_m):
            self.torques_n_m = [0.0, 0.0]
            self.stats.watchdog_zeroed += 1
        x, y = self.device_xy()
        try:
            fx, fy = joint_force(x, y, self.torques_n_m[0], self.torques_n_m[1], self.d_m)
        except ValueError:
            fx = fy = 0.0
        self.stats.max_force_n = max(self.stats.max_force_n, math.hypot(fx, fy))
        f = self.config.force_to_ve((fx, fy, 0.0))
        self.force_n = clamp_force(f, self.config.max_force_n)
        self.hand.step(self.behaviour.command(t_s), self.force_n, dt_s)

    def _read(self, now: float) -> None:
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:                     # EIO: no host has the port open
            time.sleep(0.005)
            return
        self._buf += data
        while self._buf:
            n = self._message_length()
            if n is None:
                break                       # incomplete: wait for more bytes
            if n == 0:
                del self._buf[0]            # not a message start
                self.stats.bad_bytes += 1
                continue
            msg = bytes(self._buf[:n])
            del self._buf[:n]
            self._handle(msg, now)

    def _message_length(self) -> int | None:
        """Bytes of the message at the buffer's start; None if incomplete; 0 if not one."""
        b = self._buf
        kind = b[0]
        if kind == 0:
            return 2 if len(b) >= 2 else None
        if kind == 1:
            i = 2
            if len(b) < i + 1:
                return None
            motors = len(_ports(b[i]))
            i += 1 + motors
            if len(b) < i + 1:
                return None
            encoders = len(_ports(b[i]))
            i += 1 + encoders
            if len(b) < i + 1:
                return None
            i += 1 + b[i]                   # sensors: count, then their pins
            if len(b) < i + 1:
                return None
            i += 1 + b[i]                   # pwms: count, then their pins
            i += 8 * encoders               # (offset, resolution) per encoder
            return i if len(b) >= i else None
        if kind == 2:
            w = self.wiring
            if w is None:
                return 0
            n = 2 + w.pwms + 4 * len(w.motor_ports)
            return n if len(b) >= n else None
        return 0

    def _handle(self, msg: bytes, now: float) -> None:
        kind = msg[0]
        if kind == 0:
            self.stats.resets += 1
            self.torques_n_m = [0.0, 0.0]
            return
        if kind == 1:
            self.wiring = _parse_wiring(msg)
            self.stats.parameter_sets += 1
            return
        w = self.wiring
        assert w is not None
        self.stats.requests += 1
        floats = msg[2 + w.pwms:]
        torques = [0.0, 0.0]
        for k, port in enumerate(w.motor_ports):
            arm = self.ARM_OF_PORT.get(port)
            tau = _F32.unpack_from(floats, 4 * k)[0]
            if arm is not None and math.isfinite(tau):
                torques[arm] = tau
        self.torques_n_m = torques
        self._last_torque_s = now
        if self.probe_mod is not None:
            self._probe(torques, now)
        elif self.record_latency and self._last_reply_s is not None:
            self.stats.reply_to_torque_s.append(now - self._last_reply_s)
        self._reply(w, now)

    def _probe(self, torques: list[float], now: float) -> None:
        """Benchmarks: the host encodes the number of the reading a force was computed
        from in the force (x, in mN, modulo ``probe_mod``); time from sending that
        reading to receiving the force. Needs a hand that does not move; decodes at the
        position of the quantised angles, the one the host computed the torques at."""
        th = self.angles_deg()
        x, y = pantograph_fk(math.radians(th[0]), math.radians(th[1]), self.d_m)
        fx, _ = joint_force(x, y, torques[0], torques[1], self.d_m)
        k = round(fx * 1000.0)
        sent = self._reply_times.pop(k, None) if k > 0 else None
        if sent is not None:
            self.stats.reply_to_torque_s.append(now - sent)

    def _reply(self, w: _Wiring, now: float) -> None:
        th = self.angles_deg()
        out = bytearray([w.device_id])
        for _ in range(w.sensors):
            out += _F32.pack(0.0)
        for port in w.encoder_ports:
            arm = self.ARM_OF_PORT.get(port)
            out += _F32.pack(th[arm] if arm is not None else 0.0)
        try:
            os.write(self._master, bytes(out))
        except OSError:
            return
        self.stats.replies += 1
        self._last_reply_s = now
        if self.probe_mod is not None:
            self._reply_times[self.stats.replies % self.probe_mod] = now


def _parse_wiring(msg: bytes) -> _Wiring:
    i = 2
    motor_ports = _ports(msg[i])
    i += 1 + len(motor_ports)
    encoder_ports = _ports(msg[i])
    i += 1 + len(encoder_ports)
    sensors = msg[i]
    i += 1 + sensors
    pwms = msg[i]
    i += 1 + pwms
    offsets, res = [], []
    for _ in encoder_ports:
        offsets.append(_F32.unpack_from(msg, i)[0])
        res.append(_F32.unpack_from(msg, i + 4)[0])
        i += 8
    return _Wiring(msg[1], motor_ports, encoder_ports, tuple(offsets), tuple(res), pwms, sensors)
