"""The serial device adapter: a USB-serial haptic device as a source of hand samples.

The haptic loop must never wait on a cable, so all serial I/O lives in two background
threads: a reader (open and reopen the port, decode, reject and count, map to VE metres,
differentiate velocity, publish the newest :class:`DeviceSample`) and a writer (the
commanded force after :mod:`.force_safety`'s clamp and stale ramp, so a device receives
zeros when anything upstream stops). The loop calls only :meth:`latest`,
:meth:`command_force` and :meth:`status`, which never block. Details: ``docs/devices.md``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any, Callable

import serial

from .adapter import DeviceRules, DeviceSample
from .device_config import DeviceConfig
from .serial_protocol import SEQ_MODULUS, Frame, encode_frame, make_decoder
from ..engine.vec import Vec3

__all__ = ["DeviceSample", "SerialDevice"]

log = logging.getLogger("cohaptic.devices")

_ZERO: Vec3 = (0.0, 0.0, 0.0)
READ_TIMEOUT_S = 0.01        # a quiet line this long ends any partial frame (truncated)
WRITE_TIMEOUT_S = 0.05
RATE_WINDOW_S = 0.5          # rx_hz is measured over windows of this length
REJECT_LOG_INTERVAL_S = 2.0  # rejected frames are summarised in the log at most this often


class SerialDevice(DeviceRules):
    """A haptic device on a serial port, speaking ``config.protocol``.

    ``path`` is the port (``/dev/ttyACM0``, ``/dev/serial/by-id/...``, or the pty an
    emulator printed). Opening is retried every ``reopen_interval_s`` until :meth:`stop`,
    so the device may be plugged in after :meth:`start`. A :class:`~.adapter.DeviceAdapter`.
    """

    kind = "serial"

    def __init__(self, path: str, config: DeviceConfig, *, reopen_interval_s: float = 0.25,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._init_rules(path, config, clock)
        self.path = path
        self.reopen_interval_s = reopen_interval_s
        self._port: serial.Serial | None = None
        self._port_lock = threading.Lock()
        self._count_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._decoder = make_decoder(config.protocol, "position")
        # Counters, owned by the reader (rejections) and writer (tx) threads.
        self._rejected_before: dict[str, int] = {}
        self._range_rejects = 0
        self._tx_frames = 0
        self._write_timeouts = 0

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "SerialDevice":
        if self._threads:
            return self
        self._stop.clear()
        self._state = "connecting"
        for name, target in (("reader", self._reader), ("writer", self._writer)):
            t = threading.Thread(target=target, name=f"serial-{name} {self.path}", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self) -> None:
        """Stop the threads; the last frame written to a connected device is a zero force."""
        self._stop.set()
        self._wake.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()
        self._write_force(_ZERO, self._command[2])
        self._close()
        self._state = "stopped"

    def __enter__(self) -> "SerialDevice":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    # ------------------------------------------------------------------ the loop's API
    def status(self) -> dict[str, Any]:
        """A snapshot for ``/api/state``: connection, rates, and rejections by reason."""
        with self._count_lock:
            rejected = self._merged_rejections()
        rejected["range"] = rejected.get("range", 0) + self._range_rejects
        out = self._rules_status(rejected, self._tx_frames)
        out.update(protocol=self.config.protocol, write_timeouts=self._write_timeouts)
        return out

    # ------------------------------------------------------------------ port handling
    def _open(self) -> bool:
        try:
            # exclusive: two sites driving one device would fight over its motors.
            port = serial.Serial(self.path, baudrate=self.config.baudrate, timeout=READ_TIMEOUT_S,
                                 write_timeout=WRITE_TIMEOUT_S, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            self._last_error = f"open failed: {exc}"
            return False
        port.reset_input_buffer()
        with self._port_lock:
            self._port = port
        with self._count_lock:           # status() must not see the swap half done
            self._rejected_before = self._merged_rejections()
            self._decoder = make_decoder(self.config.protocol, "position")
        was_unplugged = self._unplugs > 0
        self._connects += 1
        self._state = "connected"
        self._stale_logged = False
        if was_unplugged:
            log.warning("serial device %s: reconnected (%s, %s protocol); forces resume",
                        self.path, self.config.name, self.config.protocol)
        else:
            log.info("serial device %s: connected (%s, %s protocol, %d-DOF)", self.path,
                     self.config.name, self.config.protocol, self.config.dof)
        return True

    def _merged_rejections(self) -> dict[str, int]:
        merged = dict(self._rejected_before)
        for reason, n in self._decoder.rejected.items():
            merged[reason] = merged.get(reason, 0) + n
        return merged

    def _close(self, only: serial.Serial | None = None) -> None:
        """Close the current port (or only ``only``, if it is still the current one: a
        writer that failed on an old port must not close the reader's fresh one)."""
        with self._port_lock:
            port = self._port
            if port is None or (only is not None and port is not only):
                return
            self._port = None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                pass

    def _lost(self, exc: BaseException, port: serial.Serial) -> None:
        """The port failed under us: an unplug. Say so once, loudly, and start retrying."""
        if self._stop.is_set() or self._port is not port:
            return                   # stopping, or the other thread already handled it
        self._close(port)
        if self._state != "unplugged":
            self._unplugs += 1
            self._state = "unplugged"
            self._last_error = f"{type(exc).__name__}: {exc}"
            log.error("serial device %s: UNPLUGGED (%s); no forces are being sent; "
                      "reopening every %.2f s", self.path, exc, self.reopen_interval_s)

    # ------------------------------------------------------------------ reader thread
    def _reader(self) -> None:
        window_start, window_frames = self._clock(), 0
        last_reject_log, logged_total = self._clock(), 0
        while not self._stop.is_set():
            port = self._port
            if port is None:
                if not self._open():
                    self._stop.wait(self.reopen_interval_s)
                continue
            try:
                data = port.read(max(1, port.in_waiting))
            except (serial.SerialException, OSError, TypeError) as exc:
                # TypeError: pyserial's read on a port closed by another thread.
                self._lost(exc, port)
                continue
            now = self._clock()
            if data:
                for frame in self._decoder.feed(data):
                    window_frames += self._accept(frame, now)
            else:
                self._decoder.drop_partial()
            if now - window_start >= RATE_WINDOW_S:
                self._rx_hz = window_frames / (now - window_start)
                window_start, window_frames = now, 0
            if now - last_reject_log >= REJECT_LOG_INTERVAL_S:
                total = self.status()["rejected_total"]
                if total > logged_total:
                    log.warning("serial device %s: %d frame(s) rejected so far %s", self.path,
                                total, self.status()["rejected"])
                    logged_total = total
                last_reject_log = now

    def _accept(self, frame: Frame, now: float) -> int:
        """Map, range-check and publish one position frame; 1 if accepted."""
        c = self.config
        self._raw = frame.values
        pos = c.to_ve(frame.values)
        if not c.in_range(pos):
            self._range_rejects += 1
            return 0
        prev = self._latest
        vel = _ZERO
        if prev is not None:
            steps = (frame.seq - prev.seq) % SEQ_MODULUS
            if 0 < steps <= 50:      # consecutive enough to differentiate
                dt = steps / c.rate_hz
                alpha = dt / (dt + 1.0 / (2.0 * math.pi * c.velocity_cutoff_hz))
                pv = prev.velocity_m_per_s
                vel = tuple(pv[a] + alpha * ((pos[a] - prev.position_m[a]) / dt - pv[a])
                            for a in range(3))  # type: ignore[assignment]
            elif steps == 0:
                return 0             # a duplicate
        self._latest = DeviceSample(frame.seq, pos, vel, now)
        self._frames += 1
        return 1

    # ------------------------------------------------------------------ writer thread
    def _writer(self) -> None:
        period_s = 1.0 / self.config.rate_hz
        while not self._stop.is_set():
            self._wake.wait(period_s)
            self._wake.clear()
            if self._stop.is_set() or self._port is None:
                continue
            out, seq = self._safe_command(self._clock())
            self._write_force(out, seq)

    def _write_force(self, force_n: Vec3, seq: int | None) -> None:
        port = self._port
        if port is None:
            return
        raw = encode_frame(self.config.protocol, "force", seq or 0, self.config.force_to_device(force_n))
        try:
            port.write(raw)
        except serial.SerialTimeoutException:
            self._write_timeouts += 1
            return
        except (serial.SerialException, OSError, TypeError) as exc:
            self._lost(exc, port)
            return
        self._written = force_n
        self._tx_frames += 1
