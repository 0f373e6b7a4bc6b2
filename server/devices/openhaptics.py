"""Geomagic Touch (3D Systems OpenHaptics) through ``pyOpenHaptics``, the ctypes wrapper
of OpenHaptics' HD library (``libHD.so``).

OpenHaptics runs its own 1 kHz servo thread and calls a scheduled callback in it; our
callback (wrapped by pyOpenHaptics' ``hd_callback``, which brackets it in a frame) reads
the handle's position from the current transform (millimetres, the Touch's frame: x
right, y up, z toward the user) and sets the force with the rules applied. The I/O
thread only watches: callbacks that stop for 0.25 s (an error ends the callback, a
lost device stops the servo loop) are an unplug, and the device is reopened.
"""

from __future__ import annotations

import contextlib
import io
import threading
from typing import Any, Sequence

from .adapter import AdapterCore, DeviceLost, MissingDeviceSupport
from .device_config import DeviceConfig

__all__ = ["GeomagicTouch", "import_openhaptics", "TOUCH_HOME_M"]

TOUCH_HOME_M = (0.0, 0.0, 0.0)          # device units (mm): near the workspace centre
WATCH_S = 0.25


def import_openhaptics() -> Any:
    """``pyOpenHaptics`` (its ``hd`` and ``hd_callback``), or one line naming what to install."""
    try:
        import importlib.util
        if importlib.util.find_spec("pyOpenHaptics") is None:
            raise ImportError
    except ImportError:
        raise MissingDeviceSupport("touch needs the pyOpenHaptics package: "
                                   "pip install 'cohaptic[openhaptics]'") from None
    try:
        from pyOpenHaptics import hd, hd_device
        from pyOpenHaptics.hd_callback import hd_callback
    except OSError as exc:
        raise MissingDeviceSupport(
            "touch needs OpenHaptics' libHD.so: install the OpenHaptics Developer Edition for Linux "
            f"and the Touch device drivers, or put libHD.so's folder on LD_LIBRARY_PATH ({exc})") from None
    return hd, hd_callback, hd_device


class GeomagicTouch(AdapterCore):
    """A Touch (or Touch X, Phantom Premium) named ``device_name`` in the OpenHaptics setup."""

    kind = "touch"
    pace = "device"

    def __init__(self, device_name: str, config: DeviceConfig, **kw: Any) -> None:
        self._hd, hd_callback, self._hd_device = import_openhaptics()
        super().__init__(device_name or "Default Device", config, **kw)
        self._device: Any = None
        self._tick = threading.Event()
        self._callbacks = 0
        self._callback_error: str | None = None
        self._servo = hd_callback(self._servo_tick)      # keep a reference: C holds the pointer

    def _servo_tick(self) -> None:
        """Runs in OpenHaptics' servo thread, between hdBeginFrame and hdEndFrame."""
        try:
            hd = self._hd
            now = self._clock()
            t = hd.get_transform()
            self._publish((t[3][0], t[3][1], t[3][2]), None, now)
            hd.set_force(list(self._safe_force_device(now)))
            self._callbacks += 1
            self._tick.set()
        except Exception as exc:                         # never raise into the C servo loop
            self._callback_error = f"{type(exc).__name__}: {exc}"

    def _open(self) -> None:
        out = io.StringIO()
        with contextlib.redirect_stdout(out):            # pyOpenHaptics prints its progress
            dev = self._hd_device.HapticDevice(callback=self._servo, device_name=self.target)
        self._device = dev
        if dev.id is None or dev.id == 0xFFFFFFFF:
            raise DeviceLost(f"hdInitDevice({self.target!r}) failed: {out.getvalue().strip()[-200:]}")
        self._tick.clear()
        if not self._tick.wait(WATCH_S):
            raise DeviceLost("the servo loop did not call back")

    def _exchange(self, force_device: Sequence[float]) -> None:
        self._tick.clear()
        if not self._tick.wait(WATCH_S):
            raise DeviceLost(f"no servo callback for {WATCH_S:g} s ({self._callback_error or 'device error'})")
        return None

    def _close(self) -> None:
        dev, self._device = self._device, None
        if dev is not None:
            with contextlib.redirect_stdout(io.StringIO()):
                dev.close()

    def _extra_status(self) -> dict[str, Any]:
        return {"servo_callbacks": self._callbacks}
