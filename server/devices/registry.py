"""Which device a site drives, from ``--device KIND:TARGET``, and its default device file.

Every kind is a :class:`~.adapter.DeviceAdapter` run in the loop process. Without a
device file a device's natural frame is placed so that its mid-workspace ("home")
lands on the site's rest position, axes unchanged (a planar device's third VE axis held
at the rest position): any session, the presets included, works out of the box. A
device file replaces that mapping entirely (``docs/devices.md``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Sequence

from ..engine.errors import CohapticError
from .adapter import DeviceAdapter, MissingDeviceSupport
from .device_config import DeviceConfig

__all__ = ["KINDS", "DeviceSpec", "parse_device_spec", "default_config", "check_support",
           "make_adapter", "effective_config"]

# kind -> (needs a target, what the target is, label)
KINDS: dict[str, tuple[bool, str, str]] = {
    "serial": (True, "PATH", "serial device"),
    "haply-2diy": (True, "PATH", "Haply 2DIY"),
    "inverse3": (True, "ws://HOST:PORT", "Haply Inverse3"),
    "touch": (False, "NAME", "Geomagic Touch"),
    "forcedimension": (False, "", "Force Dimension device"),
}


@dataclass(frozen=True)
class DeviceSpec:
    kind: str
    target: str


def parse_device_spec(text: str) -> DeviceSpec:
    """``KIND[:TARGET]`` -> :class:`DeviceSpec`; a one-line error naming the choices."""
    kind, _, target = text.partition(":")
    if kind not in KINDS:
        raise CohapticError(f"--device {text!r}: choose sim, ws, " + ", ".join(
            f"{k}:{v[1]}" if v[0] else (f"{k}[:{v[1]}]" if v[1] else k) for k, v in KINDS.items()))
    if KINDS[kind][0] and not target:
        raise CohapticError(f"--device {kind} needs a target: --device {kind}:{KINDS[kind][1]}")
    return DeviceSpec(kind, target)


Frame = tuple[tuple[float, float, float], float, int, tuple[int, int, int]]


def _home(kind: str) -> Frame:
    """(home in device units, metres per device unit, dof, device axis per VE axis) of a
    kind's natural frame. The VE's y is up (the wall is below the box)."""
    if kind == "haply-2diy":
        from .haply_2diy import HAPLY_HOME_M
        return HAPLY_HOME_M, 1.0, 2, (0, 1, -1)
    if kind == "inverse3":
        from .inverse3 import INVERSE3_HOME_M
        return INVERSE3_HOME_M, 1.0, 3, (0, 1, 2)
    if kind == "touch":                         # millimetres; x right, y up, z toward the user
        return (0.0, 0.0, 0.0), 0.001, 3, (0, 1, 2)
    # forcedimension: metres, origin at the centre; x toward the user, y right, z up
    return (0.0, 0.0, 0.0), 1.0, 3, (1, 2, 0)


def default_config(kind: str, rest_m: Sequence[float]) -> DeviceConfig:
    """The mapping used without a device file: home onto ``rest_m``, axes unchanged."""
    label = KINDS[kind][2]
    if kind == "serial":
        return DeviceConfig(name=label)
    home, scale, dof, axes = _home(kind)
    offset = tuple(rest_m[a] - (scale * home[m] if m >= 0 else 0.0) for a, m in enumerate(axes))
    return DeviceConfig(dof=dof, axes=axes, scale=(scale, scale, scale), offset_m=offset, name=label,  # type: ignore[arg-type]
                        workspace_m=(tuple(r - 0.25 for r in rest_m), tuple(r + 0.25 for r in rest_m)))  # type: ignore[arg-type]


def effective_config(kind: str, given: DeviceConfig | None, rest_m: Sequence[float],
                     session_max_force_n: float) -> DeviceConfig:
    """The device file's settings (or the default), with the smaller force limit."""
    cfg = given if given is not None else default_config(kind, rest_m)
    changes: dict[str, Any] = {"max_force_n": min(cfg.max_force_n, session_max_force_n)}
    if given is not None and cfg.name == "serial device" and kind != "serial":
        changes["name"] = KINDS[kind][2]
    return dataclasses.replace(cfg, **changes)


def check_support(kind: str) -> None:
    """Raise :class:`MissingDeviceSupport` (one line) if the kind's package or vendor
    library is missing; meant for the command line, before anything starts."""
    if kind == "haply-2diy":
        from .haply_2diy import import_haply
        import_haply()
    elif kind == "inverse3":
        try:
            import websockets.sync.client  # noqa: F401
        except ImportError:
            raise MissingDeviceSupport("inverse3 needs the websockets package: "
                                       "pip install 'cohaptic[haply]'") from None
    elif kind == "touch":
        from .openhaptics import import_openhaptics
        import_openhaptics()
    elif kind == "forcedimension":
        from .forcedimension import import_dhd
        import_dhd()


def make_adapter(spec: DeviceSpec, config: DeviceConfig) -> DeviceAdapter:
    """The adapter for ``spec`` (not started)."""
    if spec.kind == "serial":
        from .serial_device import SerialDevice
        return SerialDevice(spec.target, config)
    if spec.kind == "haply-2diy":
        from .haply_2diy import Haply2DIY
        return Haply2DIY(spec.target, config)
    if spec.kind == "inverse3":
        from .inverse3 import Inverse3
        return Inverse3(spec.target, config)
    if spec.kind == "touch":
        from .openhaptics import GeomagicTouch
        return GeomagicTouch(spec.target, config)
    from .forcedimension import ForceDimension
    return ForceDimension(spec.target, config)
