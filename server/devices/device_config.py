"""A serial device's settings: wire protocol, axes, units, force limit, rate.

Devices speak their own units and axes (a Haply reports its end effector in metres in
its own frame, a Hapkit in degrees of its sector pulley, a home-made rig in millimetres
or encoder counts). The adapter maps each reading into the VE's world frame:

    ve[a] = offset_m[a] + scale[a] * device[axes[a]]     (ve[a] = offset_m[a] if axes[a] = -1)

and maps forces back along the same axes, keeping the sign of ``scale`` (so a flipped
axis pushes the right way) and multiplying by ``force_units_per_n``.

Loaded from the ``[device]`` table of a TOML device file (see ``docs/devices.md``);
unknown keys and bad values fail loudly, naming the field.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from ..engine import defaults as D
from ..engine.errors import CohapticError
from .force_safety import RAMP_S, STALE_AFTER_S
from .serial_protocol import PROTOCOLS
from ..engine.vec import Vec3

__all__ = ["DeviceConfigError", "DeviceConfig", "load_device_config", "parse_device_config"]


class DeviceConfigError(CohapticError, ValueError):
    """A device file or setting is invalid; the message names the field."""

    def __init__(self, field_name: str, problem: str) -> None:
        self.field = field_name
        self.problem = problem
        super().__init__(f"device.{field_name}: {problem}")


def _default_axes(dof: int) -> tuple[int, int, int]:
    return (0, 1, -1) if dof == 2 else (0, 1, 2)


@dataclass(frozen=True)
class DeviceConfig:
    """Everything the adapter needs to turn device frames into VE samples and back."""

    dof: int = 2
    protocol: str = "binary"
    axes: tuple[int, int, int] | None = None       # device axis per VE axis; None: by dof
    scale: Vec3 = (1.0, 1.0, 1.0)                  # VE metres per device unit (sign flips)
    offset_m: Vec3 = (0.0, 0.0, 0.0)
    force_units_per_n: float = 1.0                 # device force unit per newton
    max_force_n: float = D.MAX_FORCE_N
    rate_hz: float = 1000.0
    baudrate: int = 115200                         # ignored by USB CDC devices
    workspace_m: tuple[Vec3, Vec3] = ((-0.15, -0.15, -0.15), (0.15, 0.15, 0.15))
    workspace_margin_m: float = 0.05               # readings further out are rejected
    stale_after_s: float = STALE_AFTER_S           # no position this long: ramp force down
    ramp_s: float = RAMP_S                         # ... to zero over this time
    velocity_cutoff_hz: float = 40.0               # low-pass of the differentiated velocity
    name: str = "serial device"
    _axes: tuple[int, int, int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _validate(self)
        object.__setattr__(self, "_axes", self.axes if self.axes is not None else _default_axes(self.dof))

    @property
    def mapped_axes(self) -> tuple[int, int, int]:
        return self._axes

    # ---- positions
    def to_ve(self, device: Sequence[float]) -> Vec3:
        """Device units/axes -> VE metres."""
        m, s, o = self._axes, self.scale, self.offset_m
        return (o[0] + (s[0] * device[m[0]] if m[0] >= 0 else 0.0),
                o[1] + (s[1] * device[m[1]] if m[1] >= 0 else 0.0),
                o[2] + (s[2] * device[m[2]] if m[2] >= 0 else 0.0))

    def to_device(self, ve_m: Sequence[float]) -> Vec3:
        """VE metres -> device units/axes (the emulator's side of :meth:`to_ve`)."""
        out = [0.0, 0.0, 0.0]
        for a, m in enumerate(self._axes):
            if m >= 0:
                out[m] = (ve_m[a] - self.offset_m[a]) / self.scale[a]
        return (out[0], out[1], out[2])

    # ---- forces
    def force_to_device(self, force_n: Sequence[float]) -> Vec3:
        """VE newtons -> device force units along device axes (unmapped VE axes drop)."""
        out = [0.0, 0.0, 0.0]
        for a, m in enumerate(self._axes):
            if m >= 0:
                out[m] = math.copysign(1.0, self.scale[a]) * force_n[a] * self.force_units_per_n
        return (out[0], out[1], out[2])

    def force_to_ve(self, device_force: Sequence[float]) -> Vec3:
        """Device force units -> VE newtons (the emulator's side of :meth:`force_to_device`)."""
        out = [0.0, 0.0, 0.0]
        for a, m in enumerate(self._axes):
            if m >= 0:
                out[a] = math.copysign(1.0, self.scale[a]) * device_force[m] / self.force_units_per_n
        return (out[0], out[1], out[2])

    def in_range(self, ve_m: Sequence[float]) -> bool:
        """Inside the workspace grown by the margin: anything else is a corrupt reading."""
        lo, hi, g = self.workspace_m[0], self.workspace_m[1], self.workspace_margin_m
        return all(lo[a] - g <= ve_m[a] <= hi[a] + g for a in range(3))


def _validate(c: DeviceConfig) -> None:
    if c.dof not in (2, 3):
        raise DeviceConfigError("dof", f"must be 2 or 3, got {c.dof!r}")
    if c.protocol not in PROTOCOLS:
        raise DeviceConfigError("protocol", f"must be one of {', '.join(PROTOCOLS)}, got {c.protocol!r}")
    axes = c.axes if c.axes is not None else _default_axes(c.dof)
    if len(axes) != 3 or any(not isinstance(m, int) or not -1 <= m < c.dof for m in axes):
        raise DeviceConfigError("axes", f"must be 3 device axis numbers in -1..{c.dof - 1} "
                                f"(-1: not mapped), got {axes!r}")
    used = [m for m in axes if m >= 0]
    if len(used) != len(set(used)):
        raise DeviceConfigError("axes", f"a device axis is mapped twice: {axes!r}")
    for a, m in enumerate(axes):
        if m >= 0 and (not math.isfinite(c.scale[a]) or c.scale[a] == 0.0):
            raise DeviceConfigError("scale", f"scale[{a}] must be finite and non-zero, got {c.scale[a]!r}")
    if not all(math.isfinite(v) for v in c.offset_m):
        raise DeviceConfigError("offset_m", "must be finite")
    for name in ("force_units_per_n", "max_force_n", "rate_hz", "velocity_cutoff_hz"):
        v = getattr(c, name)
        if not (math.isfinite(v) and v > 0):
            raise DeviceConfigError(name, f"must be > 0, got {v!r}")
    for name in ("workspace_margin_m", "stale_after_s", "ramp_s"):
        v = getattr(c, name)
        if not (math.isfinite(v) and v >= 0):
            raise DeviceConfigError(name, f"must be >= 0, got {v!r}")
    lo, hi = c.workspace_m
    if any(not (math.isfinite(l) and math.isfinite(h) and l <= h) for l, h in zip(lo, hi)):
        raise DeviceConfigError("workspace_m", f"min corner must not exceed max corner: {c.workspace_m!r}")
    if c.baudrate <= 0:
        raise DeviceConfigError("baudrate", f"must be > 0, got {c.baudrate!r}")


# --------------------------------------------------------------------------- files
_KEYS = {"dof", "protocol", "axes", "scale", "offset_m", "force_units_per_n", "max_force_n",
         "rate_hz", "baudrate", "workspace_m", "workspace_margin_m", "stale_after_s", "ramp_s",
         "velocity_cutoff_hz", "name"}


def _float(name: str, value: int | float) -> float:
    """``float(value)``; an integer too large for a float is a :class:`DeviceConfigError`."""
    try:
        return float(value)
    except OverflowError:
        raise DeviceConfigError(name, f"must be a finite number, got an integer of "
                                      f"{len(str(value))} digits") from None


def _vec(name: str, value: Any) -> Vec3:
    if not isinstance(value, (list, tuple)) or len(value) != 3 or any(
            isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
        raise DeviceConfigError(name, f"must be a list of 3 numbers, got {str(value)[:80]!r}")
    return (_float(name, value[0]), _float(name, value[1]), _float(name, value[2]))


def parse_device_config(table: Mapping[str, Any]) -> DeviceConfig:
    """A :class:`DeviceConfig` from a ``[device]`` table (a dict)."""
    unknown = sorted(set(table) - _KEYS)
    if unknown:
        raise DeviceConfigError(unknown[0], f"unknown key; known keys: {', '.join(sorted(_KEYS))}")
    kw: dict[str, Any] = {}
    for key, value in table.items():
        if key in ("scale", "offset_m"):
            kw[key] = _vec(key, value)
        elif key == "axes":
            if not isinstance(value, list) or any(isinstance(m, bool) or not isinstance(m, int) for m in value):
                raise DeviceConfigError("axes", f"must be a list of 3 integers, got {value!r}")
            kw[key] = tuple(value)
        elif key == "workspace_m":
            if not isinstance(value, list) or len(value) != 2:
                raise DeviceConfigError(key, "must be [[xmin, ymin, zmin], [xmax, ymax, zmax]]")
            kw[key] = (_vec("workspace_m[0]", value[0]), _vec("workspace_m[1]", value[1]))
        elif key in ("dof", "baudrate"):
            if isinstance(value, bool) or not isinstance(value, int):
                raise DeviceConfigError(key, f"must be an integer, got {value!r}")
            kw[key] = value
        elif key in ("protocol", "name"):
            if not isinstance(value, str):
                raise DeviceConfigError(key, f"must be a string, got {value!r}")
            kw[key] = value
        else:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise DeviceConfigError(key, f"must be a number, got {value!r}")
            kw[key] = _float(key, value)
    return DeviceConfig(**kw)


def load_device_config(path: str | Path) -> DeviceConfig:
    """Read a TOML device file whose settings are in its ``[device]`` table."""
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise DeviceConfigError("file", f"no device file {str(p)!r}") from None
    except tomllib.TOMLDecodeError as exc:
        raise DeviceConfigError("file", f"{p}: not valid TOML: {exc}") from None
    table = doc.get("device")
    if not isinstance(table, dict):
        raise DeviceConfigError("file", f"{p}: needs a [device] table")
    return parse_device_config(table)
