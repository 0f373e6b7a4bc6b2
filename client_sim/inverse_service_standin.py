"""A stand-in for the Haply Inverse Service: a websocket server on loopback that pushes
Inverse3 state messages and takes ``set_cursor_force`` commands, in the JSON the
IsaacLab Haply integration reads and writes (:mod:`cohaptic.devices.inverse3`).

Behind it is a simulated hand on a 3-DOF device (the engine's hand model, driven by a
behaviour, in the VE frame, mapped to the device frame by the device file): each tick
it sends the cursor position and velocity, and the newest force commanded acts back on
the hand. Like the real device it zeroes a force not refreshed for 50 ms.
"""

from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import dataclass

from cohaptic.devices.device_config import DeviceConfig
from cohaptic.devices.force_safety import clamp_force
from cohaptic.engine.users import Behaviour, SimulatedHand, hold

__all__ = ["InverseServiceStandIn", "ServiceStats"]


@dataclass
class ServiceStats:
    connections: int = 0
    states: int = 0
    commands: int = 0
    bad_commands: int = 0
    max_force_n: float = 0.0


class InverseServiceStandIn:
    """Serve on ``ws://127.0.0.1:port`` (0: a free port; see :attr:`url`)."""

    def __init__(self, *, config: DeviceConfig | None = None, behaviour: Behaviour | None = None,
                 hand: SimulatedHand | None = None, port: int = 0, rate_hz: float = 1000.0,
                 device_id: str = "0A1B", watchdog_s: float = 0.05) -> None:
        from websockets.sync.server import serve

        self.config = config or DeviceConfig(dof=3)
        self.rate_hz = rate_hz
        self.hand = hand or SimulatedHand(position_m=(0.0, 0.0, 0.0), control_period_s=1.0 / rate_hz)
        self.behaviour = behaviour or hold(self.hand.position)
        self.device_id = device_id
        self.watchdog_s = watchdog_s
        self.stats = ServiceStats()
        self.force_n: tuple[float, float, float] = (0.0, 0.0, 0.0)   # VE newtons on the hand
        self._lock = threading.Lock()
        self._server = serve(self._serve, "127.0.0.1", port, compression=None, ping_interval=None)
        self.port = self._server.socket.getsockname()[1]
        self.url = f"ws://127.0.0.1:{self.port}"
        self._thread: threading.Thread | None = None
        self._clients: set = set()
        self._t0 = time.monotonic()

    def start(self) -> "InverseServiceStandIn":
        self._thread = threading.Thread(target=self._server.serve_forever, name="inverse-service",
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving and drop the clients: to them, the device is unplugged."""
        self._server.shutdown()
        for ws in list(self._clients):
            try:
                ws.close()
            except Exception:
                pass
        if self._thread is not None:
            self._thread.join(timeout=3.0)

    def __enter__(self) -> "InverseServiceStandIn":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _state(self) -> str:
        c = self.config
        p = c.to_device(self.hand.position)
        v = [0.0, 0.0, 0.0]
        for a, m in enumerate(c.mapped_axes):
            if m >= 0:
                v[m] = self.hand.velocity[a] / c.scale[a]
        return json.dumps({
            "inverse3": [{"device_id": self.device_id, "config": {"type": "inverse3"},
                          "state": {"cursor_position": dict(zip("xyz", p)),
                                    "cursor_velocity": dict(zip("xyz", v))}}],
            "wireless_verse_grip": []})

    def _command(self, text: str, now: float) -> None:
        try:
            cmd = json.loads(text)["inverse3"][0]
            vals = cmd["commands"]["set_cursor_force"]["values"]
            f = (float(vals["x"]), float(vals["y"]), float(vals["z"]))
            if cmd["device_id"] != self.device_id or not all(math.isfinite(x) for x in f):
                raise ValueError("wrong device or non-finite force")
        except (ValueError, KeyError, TypeError, IndexError):
            self.stats.bad_commands += 1
            return
        self.stats.commands += 1
        self.stats.max_force_n = max(self.stats.max_force_n, math.hypot(*f))
        self.force_n = clamp_force(self.config.force_to_ve(f), self.config.max_force_n)
        self._last_command_s = now

    def _serve(self, ws) -> None:
        self.stats.connections += 1
        self._clients.add(ws)
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        self._last_command_s = -math.inf
        try:
            while True:
                now = time.monotonic()
                if now - self._last_command_s > self.watchdog_s:
                    self.force_n = (0.0, 0.0, 0.0)
                with self._lock:
                    self.hand.step(self.behaviour.command(now - self._t0), self.force_n, period)
                    ws.send(self._state())
                self.stats.states += 1
                next_t += period
                if now - next_t > 0.1:
                    next_t = now
                while True:                 # take every command that arrives before the next tick
                    wait = next_t - time.monotonic()
                    try:
                        text = ws.recv(timeout=max(0.0, wait))
                    except TimeoutError:
                        break
                    self._command(text, time.monotonic())
        except Exception:                   # the client went away
            return
        finally:
            self._clients.discard(ws)
