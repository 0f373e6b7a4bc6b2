"""Force Dimension devices (delta, omega, sigma, Novint Falcon) through ``forcedimension-core``,
the ctypes bindings of the Force Dimension SDK (``libdrd``).

Polled at the device file's ``rate_hz`` on absolute deadlines: each exchange is
``dhd.setForce`` then ``dhd.getPosition`` (metres, the device's frame: x toward the
user, y right, z up). A negative return code is the SDK's error (a lost USB link,
usually): the adapter closes the device and reopens it every 0.25 s. The SDK's library
is found by the bindings' own search (``FDSDK`` pointing at the SDK folder, or
``/usr/local/lib/libdrd.so``).
"""

from __future__ import annotations

from typing import Any, Sequence

from .adapter import AdapterCore, DeviceLost, MissingDeviceSupport
from .device_config import DeviceConfig

__all__ = ["ForceDimension", "import_dhd", "FORCEDIMENSION_HOME_M"]

FORCEDIMENSION_HOME_M = (0.0, 0.0, 0.0)     # the SDK's origin is the workspace centre


def import_dhd() -> Any:
    """``forcedimension_core.dhd``, or one line naming what to install."""
    import importlib.util
    if importlib.util.find_spec("forcedimension_core") is None:
        raise MissingDeviceSupport("forcedimension needs the forcedimension-core package: "
                                   "pip install 'cohaptic[forcedimension]'") from None
    import contextlib
    import io
    try:
        with contextlib.redirect_stderr(io.StringIO()):   # its own search notes: ours is the line
            from forcedimension_core import dhd           # loads libdrd on import
    except (ImportError, OSError, AttributeError) as exc:
        raise MissingDeviceSupport(
            "forcedimension needs the Force Dimension SDK's libdrd (>= 3.16): install the SDK "
            f"and set FDSDK to its folder ({type(exc).__name__}: {str(exc).splitlines()[0]})") from None
    return dhd


class ForceDimension(AdapterCore):
    """The first Force Dimension device the SDK finds (``target`` is only a label)."""

    kind = "forcedimension"
    pace = "rate"

    def __init__(self, target: str, config: DeviceConfig, **kw: Any) -> None:
        self._dhd = import_dhd()
        super().__init__(target or "first device", config, **kw)
        self._id = -1
        self._pos = [0.0, 0.0, 0.0]
        self.system_name: str | None = None

    def _error(self, what: str) -> DeviceLost:
        return DeviceLost(f"{what}: {self._dhd.errorGetLastStr()}")

    def _open(self) -> None:
        dhd = self._dhd
        ident = dhd.open()
        if ident < 0:
            raise self._error("dhdOpen")
        self._id = ident
        self.system_name = dhd.getSystemName(ident)
        if dhd.enableForce(True, ident) < 0:
            raise self._error("dhdEnableForce")

    def _exchange(self, force_device: Sequence[float]) -> tuple[Sequence[float], None]:
        dhd = self._dhd
        if dhd.setForce([force_device[0], force_device[1], force_device[2]], self._id) < 0:
            raise self._error("dhdSetForce")
        if dhd.getPosition(self._pos, self._id) < 0:
            raise self._error("dhdGetPosition")
        return self._pos, None

    def _close(self) -> None:
        if self._id >= 0:
            ident, self._id = self._id, -1
            self._dhd.close(ident)

    def _extra_status(self) -> dict[str, Any]:
        return {"system": self.system_name}
