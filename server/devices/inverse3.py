"""Haply Inverse3 through the Haply Inverse Service's websocket JSON.

The service pushes one state message per device tick and takes one command in answer,
the exchange the IsaacLab Haply integration uses (the messages are in ``docs/devices.md``):
``{"inverse3": [{"device_id", "state": {"cursor_position", "cursor_velocity"}}]}`` in,
``{"inverse3": [{"device_id", "commands": {"set_cursor_force": {"values"}}}]}`` out,
each vector an ``{"x", "y", "z"}`` object. Metres and newtons in the Inverse3's own
frame; the device file maps them. Other devices in a state message are ignored.
"""

from __future__ import annotations

import json
import math
from typing import Any, Sequence

from .adapter import AdapterCore, DeviceLost, MissingDeviceSupport
from .device_config import DeviceConfig

__all__ = ["Inverse3", "INVERSE3_HOME_M", "parse_state", "encode_force_command"]

INVERSE3_HOME_M = (0.0, -0.15, 0.15)   # mid-workspace, device frame: mapped onto the rest position
RECV_TIMEOUT_S = 0.25                  # no state for this long: the service is lost


def parse_state(text: str | bytes) -> tuple[str, tuple[float, float, float],
                                            tuple[float, float, float] | None] | None:
    """(device id, position, velocity or None) of the first Inverse3 in a state
    message, or None when it carries none. Raises ValueError on a malformed message."""
    data = json.loads(text)
    devices = data.get("inverse3") if isinstance(data, dict) else None
    if not devices:
        return None
    dev = devices[0]
    state = dev.get("state") or {}
    pos = state.get("cursor_position")
    if not isinstance(pos, dict):
        return None
    p = (float(pos["x"]), float(pos["y"]), float(pos["z"]))
    vel = state.get("cursor_velocity")
    v = (float(vel["x"]), float(vel["y"]), float(vel["z"])) if isinstance(vel, dict) else None
    return str(dev.get("device_id", "")), p, v


def encode_force_command(device_id: str, force_n: Sequence[float]) -> str:
    """The command that sets the cursor force (newtons, device frame)."""
    values = {"x": float(force_n[0]), "y": float(force_n[1]), "z": float(force_n[2])}
    return json.dumps({"inverse3": [{"device_id": device_id,
                                     "commands": {"set_cursor_force": {"values": values}}}]})


class Inverse3(AdapterCore):
    """An Inverse3 behind the Inverse Service at ``url`` (``ws://HOST:PORT``)."""

    kind = "inverse3"
    pace = "device"

    def __init__(self, url: str, config: DeviceConfig, **kw: Any) -> None:
        try:
            from websockets.sync.client import connect
        except ImportError:
            raise MissingDeviceSupport("inverse3 needs the websockets package: "
                                       "pip install 'cohaptic[haply]'") from None
        super().__init__(url, config, **kw)
        self._connect = connect
        self._ws: Any = None
        self.device_id: str | None = None
        self._bad = 0

    def _open(self) -> None:
        self._ws = self._connect(self.target, open_timeout=1.0, ping_interval=None,
                                 max_size=1 << 16, compression=None)
        self.device_id = None

    def _exchange(self, force_device: Sequence[float]) -> tuple[Sequence[float], Any] | None:
        ws = self._ws
        try:
            text = ws.recv(timeout=RECV_TIMEOUT_S)
        except TimeoutError:
            raise DeviceLost(f"no state from the Inverse Service for {RECV_TIMEOUT_S:g} s") from None
        try:
            got = parse_state(text)
        except (ValueError, KeyError, TypeError, AttributeError):
            self._reject("format")
            return None
        if got is None:
            return None
        self.device_id, pos, vel = got
        # the newest command, with the rules applied now (the wait for the state took time)
        ws.send(encode_force_command(self.device_id, self._safe_force_device(self._clock())))
        if vel is not None and not all(math.isfinite(v) for v in vel):
            vel = None
        return pos, vel

    def _close(self) -> None:
        ws, self._ws = self._ws, None
        if ws is not None:
            ws.close()

    def _extra_status(self) -> dict[str, Any]:
        return {"device_id": self.device_id}
