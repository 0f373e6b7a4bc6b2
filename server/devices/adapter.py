"""One device layer: the interface every haptic device implements, and its shared rules.

The loop needs three calls that never block (:meth:`DeviceAdapter.latest`,
:meth:`~DeviceAdapter.command_force`, :meth:`~DeviceAdapter.status`) whatever the device:
a serial board, a Haply through its maker's library, a vendor SDK over ctypes. The rules
live here once, in :class:`AdapterCore`: the device file's workspace mapping (device frame
and units to VE metres and back, :mod:`.device_config`), the force clamp and stale-data
ramp (:mod:`.force_safety`), unplug/replug with a reopen every 0.25 s, and the status
dictionary shown in ``GET /api/state``. A vendor adapter supplies only ``_open``,
``_exchange`` (write a force in device units, return a reading) and ``_close``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Protocol, Sequence, runtime_checkable

from ..engine.errors import CohapticError
from .device_config import DeviceConfig
from .force_safety import safe_force
from ..engine.vec import Vec3

__all__ = ["DeviceSample", "DeviceAdapter", "DeviceRules", "AdapterCore", "MissingDeviceSupport", "DeviceLost"]

log = logging.getLogger("cohaptic.devices")

_ZERO: Vec3 = (0.0, 0.0, 0.0)
RATE_WINDOW_S = 0.5
# A request/answer device is asked for a reading this long before the loop's tick: the
# site's loop spins (holding the interpreter) for up to 0.2 ms before its deadline, and
# the exchange must be done by then, or the reading misses the tick.
REFRESH_LEAD_S = 0.0005


@dataclass(frozen=True, slots=True)
class DeviceSample:
    """One position reading in the VE frame, with the monotonic time it was received."""

    seq: int
    position_m: Vec3
    velocity_m_per_s: Vec3
    received_s: float


class MissingDeviceSupport(CohapticError, RuntimeError):
    """A device's Python package or vendor library is not installed; the message is one
    line naming what to install."""


class DeviceLost(CohapticError, RuntimeError):
    """The device stopped answering or its library reported an error: an unplug."""


@runtime_checkable
class DeviceAdapter(Protocol):
    """What the haptic loop uses; none of these calls may block on the device."""

    kind: str
    config: DeviceConfig

    def start(self) -> "DeviceAdapter": ...
    def stop(self) -> None: ...
    def latest(self) -> DeviceSample | None: ...
    def command_force(self, force_n: Sequence[float], seq: int | None = None) -> None: ...
    def status(self) -> dict[str, Any]: ...
    def wait_connected(self, timeout_s: float) -> bool: ...


class DeviceRules:
    """The loop-facing half that every device shares: the newest sample, the commanded
    force after the clamp and stale ramp (:func:`.force_safety.safe_force`, on the older
    of the sample and the command), its log lines, and the common status keys. The I/O
    side (one exchange thread, or a serial reader and writer) is the subclass's."""

    kind = "device"

    def _init_rules(self, target: str, config: DeviceConfig, clock: Callable[[], float]) -> None:
        self.target = target
        self.config = config
        self._clock = clock
        self._wake = threading.Event()          # set by each command: the I/O side renders it
        self._latest: DeviceSample | None = None
        self._command: tuple[Vec3, float, int | None] = (_ZERO, -math.inf, None)
        self._written: Vec3 = _ZERO
        self._state = "stopped"
        self._last_error: str | None = None
        self._frames = 0
        self._unplugs = 0
        self._connects = 0
        self._rx_hz = 0.0
        self._stale_logged = False
        self._raw: Vec3 | None = None           # the newest reading in device units (calibration)

    def latest(self) -> DeviceSample | None:
        """The newest good sample (VE frame), or None before the first. Never blocks."""
        return self._latest

    def command_force(self, force_n: Sequence[float], seq: int | None = None) -> None:
        """Ask for ``force_n`` (VE newtons), computed from sample ``seq`` (default: the
        newest); the I/O side renders it after the rules. Never blocks."""
        if seq is None:
            s = self._latest
            seq = s.seq if s is not None else None
        self._command = ((float(force_n[0]), float(force_n[1]), float(force_n[2])), self._clock(), seq)
        self._wake.set()

    def wait_connected(self, timeout_s: float) -> bool:
        """Block until connected (for tools and tests, never for the haptic loop)."""
        deadline = self._clock() + timeout_s
        while self._state != "connected":
            if self._clock() >= deadline:
                return False
            time.sleep(0.005)
        return True

    def _safe_command(self, now: float) -> tuple[Vec3, int | None]:
        """The commanded force (VE newtons) after the clamp and the stale ramp, and the
        sample number it was computed from."""
        force, commanded_s, seq = self._command
        s = self._latest
        sample_age = now - s.received_s if s is not None else math.inf
        age = max(sample_age, now - commanded_s)
        c = self.config
        self._log_staleness(age > c.stale_after_s, s is not None and commanded_s > -math.inf,
                            sample_age >= now - commanded_s, age)
        return safe_force(force, c.max_force_n, age, stale_after_s=c.stale_after_s, ramp_s=c.ramp_s), seq

    def _log_staleness(self, stale: bool, armed: bool, position_is_older: bool, age_s: float) -> None:
        """One warning when the data goes stale (once positions and commands have both
        been seen), one info line when it is fresh again."""
        if stale and armed and not self._stale_logged:
            self._stale_logged = True
            log.warning("%s %s: no %s for %.0f ms; ramping force to zero", self.kind, self.target,
                        "position" if position_is_older else "force command", age_s * 1e3)
        elif not stale and self._stale_logged:
            self._stale_logged = False
            log.info("%s %s: positions and commands fresh again", self.kind, self.target)

    def _rules_status(self, rejected: dict[str, int], tx_frames: int) -> dict[str, Any]:
        """The status keys every device shows in ``/api/state``."""
        s = self._latest
        age = self._clock() - s.received_s if s is not None else math.inf
        return {
            "kind": self.kind,
            "state": self._state,
            "connected": self._state == "connected",
            "port": self.target,
            "name": self.config.name,
            "rx_hz": round(self._rx_hz, 1),
            "frames": self._frames,
            "tx_frames": tx_frames,
            "rejected": {k: v for k, v in sorted(rejected.items()) if v},
            "rejected_total": sum(rejected.values()),
            "unplugs": self._unplugs,
            "connects": self._connects,
            "sample_age_s": None if math.isinf(age) else age,
            "stale": age > self.config.stale_after_s,
            "force_n": list(self._written),
            "max_force_n": self.config.max_force_n,
            "last_error": self._last_error,
            "device_position": list(self._raw) if self._raw is not None else None,
        }


class AdapterCore(DeviceRules):
    """The shared rules, and one I/O thread that runs a vendor adapter's exchange.

    Subclasses implement ``_open()`` (raise on failure), ``_exchange(force_device)``
    (render a force given in device units along device axes; return the newest reading
    ``(position, velocity or None)`` in device units, or None when nothing new arrived)
    and ``_close()``. ``pace`` is ``"command"`` for devices whose exchange is driven by the
    loop's force commands (a request/answer board: one round trip per tick), or
    ``"rate"`` for devices polled at ``config.rate_hz`` on absolute deadlines, or
    ``"device"`` for devices that push readings (the exchange blocks until one arrives).
    """

    kind = "device"
    pace = "rate"

    def __init__(self, target: str, config: DeviceConfig, *, reopen_interval_s: float = 0.25,
                 clock: Callable[[], float] = time.monotonic, record_latency: bool = False) -> None:
        self._init_rules(target, config, clock)
        self.reopen_interval_s = reopen_interval_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._rejected: dict[str, int] = {}
        self._seq = 0
        self._tx = 0
        self._window = (clock(), 0)
        self._linear = self._linear_map()
        # device-to-force latency (benchmarks): sample received -> force from it written
        self.record_latency = record_latency
        self.force_latencies_s: list[float] = []
        self._received_at: dict[int, float] = {}

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "AdapterCore":
        """Start the I/O thread (idempotent); returns self."""
        if self._thread is None:
            self._stop.clear()
            self._state = "connecting"
            self._thread = threading.Thread(target=self._run, name=f"{self.kind} {self.target}",
                                            daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread; a connected device is sent a zero force before it is closed."""
        self._command = (_ZERO, self._clock(), None)
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=3.0)
            self._thread = None
        if self._state == "connected":
            try:
                self._exchange(_ZERO)
            except Exception:
                pass
            self._written = _ZERO
        self._safe_close()
        self._state = "stopped"

    def __enter__(self) -> "AdapterCore":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    # ------------------------------------------------------------------ the loop's API
    def status(self) -> dict[str, Any]:
        """A snapshot for ``/api/state``: the same keys for every adapter."""
        out = self._rules_status(dict(self._rejected), self._tx)
        out.update(self._extra_status())
        return out

    # ------------------------------------------------------------------ for subclasses
    def _open(self) -> None:
        raise NotImplementedError

    def _exchange(self, force_device: Vec3) -> tuple[Sequence[float], Sequence[float] | None] | None:
        raise NotImplementedError

    def _close(self) -> None:
        pass

    def _extra_status(self) -> dict[str, Any]:
        return {}

    # ------------------------------------------------------------------ the rules
    def _linear_map(self) -> tuple[tuple[int, float], ...]:
        c = self.config
        return tuple((m, c.scale[a]) for a, m in enumerate(c.mapped_axes))

    def _reject(self, reason: str) -> None:
        self._rejected[reason] = self._rejected.get(reason, 0) + 1

    def _publish(self, device_pos: Sequence[float], device_vel: Sequence[float] | None,
                 now: float) -> bool:
        """Map one reading to the VE frame, check it, differentiate if needed, publish."""
        vals = (float(device_pos[0]), float(device_pos[1]),
                float(device_pos[2]) if len(device_pos) > 2 else 0.0)
        if not all(math.isfinite(v) for v in vals):
            self._reject("non_finite")
            return False
        c = self.config
        self._raw = vals
        pos = c.to_ve(vals)
        if not c.in_range(pos):
            self._reject("range")
            return False
        prev = self._latest
        if device_vel is not None and all(math.isfinite(v) for v in device_vel):
            dv = (float(device_vel[0]), float(device_vel[1]),
                  float(device_vel[2]) if len(device_vel) > 2 else 0.0)
            vel: Vec3 = tuple(s * dv[m] if m >= 0 else 0.0 for m, s in self._linear)  # type: ignore[assignment]
        elif prev is not None and now > prev.received_s:
            dt = now - prev.received_s
            if dt > 0.1:                     # a gap: restart the estimate
                vel = _ZERO
            else:
                alpha = 1.0 - math.exp(-2.0 * math.pi * c.velocity_cutoff_hz * dt)
                pv = prev.velocity_m_per_s
                vel = tuple(pv[a] + alpha * ((pos[a] - prev.position_m[a]) / dt - pv[a])
                            for a in range(3))  # type: ignore[assignment]
        else:
            vel = prev.velocity_m_per_s if prev is not None else _ZERO
        self._seq = (self._seq + 1) % (1 << 31)
        self._latest = DeviceSample(self._seq, pos, vel, now)
        if self.record_latency:
            self._received_at[self._seq] = now
            self._received_at.pop(self._seq - 256, None)
        self._frames += 1
        start, n = self._window
        if now - start >= RATE_WINDOW_S:
            self._rx_hz = (n + 1) / (now - start)
            self._window = (now, 0)
        else:
            self._window = (start, n + 1)
        return True

    def _safe_force_device(self, now: float) -> Vec3:
        """The commanded force after the clamp and the stale ramp, in device units."""
        out, seq = self._safe_command(now)
        if self.record_latency and seq is not None:
            rx = self._received_at.pop(seq, None)
            if rx is not None:
                self.force_latencies_s.append(now - rx)
        self._written = out
        return self.config.force_to_device(out)

    # ------------------------------------------------------------------ connection
    def _connected(self) -> None:
        was_lost = self._unplugs > 0
        self._connects += 1
        self._state = "connected"
        self._stale_logged = False
        if was_lost:
            log.warning("%s %s: reconnected (%s); forces resume", self.kind, self.target, self.config.name)
        else:
            log.info("%s %s: connected (%s)", self.kind, self.target, self.config.name)

    def _lost(self, exc: BaseException) -> None:
        """The device failed under us: say so once, loudly, close, and start retrying."""
        self._safe_close()
        self._written = _ZERO
        self._last_error = f"{type(exc).__name__}: {exc}"
        if self._state != "unplugged":
            self._unplugs += 1
            self._state = "unplugged"
            log.error("%s %s: UNPLUGGED (%s); no forces are being sent; reopening every %.2f s",
                      self.kind, self.target, exc, self.reopen_interval_s)

    def _safe_close(self) -> None:
        try:
            self._close()
        except Exception as exc:            # closing a dead device may fail too
            self._last_error = self._last_error or f"close: {exc!r}"

    # ------------------------------------------------------------------ the I/O thread
    def _refresh_before_tick(self, period: float) -> None:
        """A request/answer device answers when asked, so ask just before the loop's next
        tick (predicted from its last command): the loop then computes from a reading a
        fraction of a millisecond old, not one taken right after its previous tick."""
        t_cmd = self._command[1]
        now = self._clock()
        if t_cmd == -math.inf or now - t_cmd > 2 * period:
            return                      # no regular loop to lock on to
        wake = t_cmd + period - REFRESH_LEAD_S
        if wake > now:
            self._stop.wait(wake - now)
        got = self._exchange(self._safe_force_device(self._clock()))
        self._tx += 1
        if got is not None:
            self._publish(got[0], got[1], self._clock())

    def _await_command(self, timeout_s: float) -> None:
        """A request/answer device: send the force computed from the reading just taken,
        as soon as the loop has it (or after one period, the newest there is)."""
        deadline = self._clock() + timeout_s
        while True:
            s = self._latest
            if s is None or self._command[2] == s.seq:
                self._wake.clear()
                return
            left = deadline - self._clock()
            if left <= 0:
                return
            self._wake.wait(left)
            self._wake.clear()

    def _run(self) -> None:
        period = 1.0 / self.config.rate_hz
        next_t = self._clock()
        while not self._stop.is_set():
            if self._state != "connected":
                try:
                    self._open()
                except MissingDeviceSupport as exc:
                    self._last_error = str(exc)
                    log.error("%s", exc)
                    self._state = "unavailable"
                    return
                except Exception as exc:
                    self._last_error = f"open failed: {type(exc).__name__}: {exc}"
                    self._safe_close()
                    self._stop.wait(self.reopen_interval_s)
                    continue
                self._connected()
                next_t = self._clock()
            if self.pace == "command":
                try:
                    self._refresh_before_tick(period)
                except Exception as exc:
                    self._lost(exc)
                    continue
                self._await_command(period)
            elif self.pace == "rate":
                next_t += period
                wait = next_t - self._clock()
                if wait > 0:
                    self._stop.wait(wait)
                elif wait < -0.1:
                    next_t = self._clock()  # fell far behind: resync
            if self._stop.is_set():
                break
            try:
                got = self._exchange(self._safe_force_device(self._clock()))
            except Exception as exc:
                self._lost(exc)
                continue
            self._tx += 1
            if got is not None:
                self._publish(got[0], got[1], self._clock())
