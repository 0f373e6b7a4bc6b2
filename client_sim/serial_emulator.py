"""A serial haptic device in software, on a real pseudo-terminal.

For tests, and for people without hardware: ``SerialEmulator`` opens a pty pair with
``os.openpty``, keeps the master, and behaves on it as a device speaking ``binary`` or
``text`` (:mod:`cohaptic.devices.serial_protocol`): at the device rate it reads the force
frames the host sent, steps a simulated hand (the engine's :class:`SimulatedHand`, driven
by a behaviour) under that force, and writes the hand's position in device units.

Like the reference sketch in ``docs/serial-protocol.md`` it has a watchdog: no force
frame for ``watchdog_s`` and it renders zero. Closing it (:meth:`stop`) is an unplug:
the host's next read of the slave fails. Faults can be injected on demand (garbage,
bursts of bad CRCs, a truncated frame, NaN values, out-of-range readings) to exercise the
adapter's rejection paths through the real tty layer.
"""

from __future__ import annotations

import dataclasses
import math
import os
import random
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Sequence

from cohaptic.devices.device_config import DeviceConfig
from cohaptic.devices.force_safety import clamp_force
from cohaptic.devices.serial_protocol import (FRAME_BYTES, SEQ_MODULUS, START, crc16, encode_frame,
                                            make_decoder)
from cohaptic.engine.users import Behaviour, SimulatedHand, hold

from .pty_device import PtyDevice

__all__ = ["FAULTS", "SerialEmulator", "EmulatorStats"]

FAULTS = ("garbage", "bad-crc", "truncated", "nan", "out-of-range")
_NAN = float("nan")


@dataclass
class EmulatorStats:
    sent: int = 0
    dropped: int = 0                 # position frames the full pty buffer refused
    forces: int = 0
    watchdog_zeroed: int = 0
    max_wire_force_n: float = 0.0    # largest force norm the host sent (before our own clamp)
    round_trips_s: list[float] = field(default_factory=list)   # position sent -> its force echo


class SerialEmulator(PtyDevice):
    """A device on a pty. ``path`` is what the host opens (the ``link`` if given: a stable
    name, like ``/dev/serial/by-id/...``, that a replugged emulator can take over)."""

    thread_name = "emulator"

    def __init__(self, *, config: DeviceConfig | None = None, protocol: str | None = None,
                 behaviour: Behaviour | None = None, hand: SimulatedHand | None = None,
                 link: str | None = None, watchdog_s: float = 0.05, record_round_trips: bool = False,
                 seed: int = 0) -> None:
        cfg = config or DeviceConfig(protocol=protocol or "binary")
        if protocol is not None and protocol != cfg.protocol:
            cfg = dataclasses.replace(cfg, protocol=protocol)
        self.config = cfg
        self.protocol = cfg.protocol
        self.hand = hand or SimulatedHand(position_m=(0.0, 0.0, 0.0), control_period_s=1.0 / cfg.rate_hz)
        self.behaviour = behaviour or hold(self.hand.position)
        self.watchdog_s = watchdog_s
        self.record_round_trips = record_round_trips
        self.stats = EmulatorStats()
        self.force_n: tuple[float, float, float] = (0.0, 0.0, 0.0)   # VE newtons being rendered
        self._rng = random.Random(seed)
        self._decoder = make_decoder(cfg.protocol, "force")
        self._pending: list[tuple[str, int]] = []
        self._lock = threading.Lock()
        self._paused_until = 0.0
        self._sent_at: dict[int, float] = {}
        self._open_pty(link)

    # ------------------------------------------------------------------ faults
    def inject(self, fault: str, count: int = 1) -> None:
        """Queue ``count`` faults of one kind (:data:`FAULTS`) for the next ticks."""
        if fault not in FAULTS:
            raise ValueError(f"unknown fault {fault!r}; choose one of {', '.join(FAULTS)}")
        with self._lock:
            self._pending.append((fault, count))

    def pause(self, duration_s: float) -> None:
        """Stop sending positions for a while, pty still open (a firmware hiccup)."""
        self._paused_until = time.monotonic() + duration_s

    @property
    def rejected(self) -> dict[str, int]:
        """Force frames this device rejected, by reason."""
        return {k: v for k, v in self._decoder.rejected.items() if v}

    # ------------------------------------------------------------------ the device loop
    def _run(self) -> None:
        period = 1.0 / self.config.rate_hz
        t0 = time.monotonic()
        next_t = t0
        seq = 0
        last_force_s = -1e9
        while not self._stop.is_set():
            now = time.monotonic()
            if next_t > now:
                time.sleep(next_t - now)
                now = time.monotonic()
            next_t += period
            if now - next_t > 0.1:
                next_t = now + period               # fell far behind (machine busy): resync
            got = self._read_forces(now)
            if got:
                last_force_s = now
            elif now - last_force_s > self.watchdog_s and any(self.force_n):
                self.force_n = (0.0, 0.0, 0.0)
                self.stats.watchdog_zeroed += 1
            self.hand.step(self.behaviour.command(now - t0), self.force_n, period)
            if now < self._paused_until:
                continue
            frame = self._position_frame(seq)
            if self._write(frame + self._faults(seq)):
                if self.record_round_trips:
                    self._sent_at[seq] = now
                    self._sent_at.pop((seq - 2000) % SEQ_MODULUS, None)
            seq = (seq + 1) % SEQ_MODULUS

    def _read_forces(self, now: float) -> bool:
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError:                              # EIO: no host has the slave open
            return False
        frames = self._decoder.feed(data)
        for f in frames:
            wire = self.config.force_to_ve(f.values)
            self.stats.max_wire_force_n = max(self.stats.max_wire_force_n, math.hypot(*wire))
            self.force_n = clamp_force(wire, self.config.max_force_n)
            self.stats.forces += 1
            sent = self._sent_at.pop(f.seq, None) if self.record_round_trips else None
            if sent is not None:
                self.stats.round_trips_s.append(now - sent)
        return bool(frames)

    def _position_frame(self, seq: int, values: Sequence[float] | None = None) -> bytes:
        v = self.config.to_device(self.hand.position) if values is None else values
        return encode_frame(self.protocol, "position", seq, v)

    def _write(self, data: bytes) -> bool:
        try:
            os.write(self._master, data)
        except (BlockingIOError, InterruptedError):
            self.stats.dropped += 1                  # host not reading: a device drops too
            return False
        except OSError:
            self.stats.dropped += 1
            return False
        self.stats.sent += 1
        return True

    def _faults(self, seq: int) -> bytes:
        """Bytes of the queued faults, sent right after a good frame."""
        with self._lock:
            pending, self._pending = self._pending, []
        out = bytearray()
        for fault, count in pending:
            for _ in range(count):
                out += self._fault_bytes(fault, seq)
        return bytes(out)

    def _fault_bytes(self, fault: str, seq: int) -> bytes:
        good = self._position_frame(seq)
        if fault == "garbage":
            junk = bytes(self._rng.randrange(256) for _ in range(37))
            return junk.replace(b"\n", b"~").replace(b"\xa5", b"~")
        if fault == "bad-crc":
            if self.protocol == "text":                # text has no CRC: a corrupt digit run
                return b"P " + str(seq).encode() + b" 0.0x1 zz 0\n"
            return good[:-1] + bytes([good[-1] ^ 0x5A])
        if fault == "truncated":
            return good[: FRAME_BYTES // 2] if self.protocol == "binary" else good[: len(good) // 2]
        if fault == "nan":
            return self._raw_nan_frame(seq)
        # out-of-range: a reading far outside the workspace (a unit mistake, a bad encoder)
        return self._position_frame(seq, self.config.to_device((5.0, 5.0, 5.0)))

    def _raw_nan_frame(self, seq: int) -> bytes:
        if self.protocol == "text":
            return f"P {seq} nan 0 0\n".encode()
        body = struct.pack("<cH3f", b"P", seq, _NAN, 0.0, 0.0)
        return START + body + struct.pack("<H", crc16(body))

