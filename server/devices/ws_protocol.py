"""The ``/ws/device`` websocket protocol: a device (real or simulated) and its site.

JSON text frames: the device opens with ``hello``, the site answers ``welcome`` (or closes
with 1008); then the device streams ``sample`` messages and the site answers each control
step with a ``force`` echoing the newest sample's ``seq``/``t_s``, so the device measures
its device-to-force round trip without a shared clock. Every parse failure raises
:class:`DeviceMessageError` with a short ``reason`` tag, so a receiver counts rejections
and keeps going. SI units in the VE's world frame; a 2-DOF device sends ``z = 0``.
Messages, fields and ranges: ``docs/device-protocol.md``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any, Mapping

from ..engine.errors import CohapticError
from ..engine.vec import Vec3

__all__ = [
    "MAX_FRAME_BYTES",
    "CLOSE_POLICY_VIOLATION",
    "REJECT_REASONS",
    "INSIDE_BOX_STEP_M",
    "inside_box_depth_m",
    "MAX_ABS_POSITION_M",
    "MAX_ABS_VELOCITY_M_PER_S",
    "MAX_FORCE_LIMIT_N",
    "MAX_RATE_HZ",
    "DeviceMessageError",
    "SampleGate",
    "MAX_SEQ",
    "Hello",
    "Welcome",
    "Sample",
    "Force",
    "DeviceMessage",
    "SiteMessage",
    "parse_device_message",
    "parse_site_message",
    "encode_hello",
    "encode_welcome",
    "encode_sample",
    "encode_force",
]

MAX_FRAME_BYTES = 4096             # a hello with a long token fits; anything bigger is abuse
CLOSE_POLICY_VIOLATION = 1008      # websocket close code for a bad token or a bad hello
REJECT_REASONS = ("json", "type", "field", "null", "non_finite", "size", "range", "workspace",
                  "jump", "inside_box")

# Sanity bounds: far outside any desktop device, tight enough to catch unit mistakes
# (millimetres sent as metres) and corrupted numbers before they reach the physics.
MAX_ABS_POSITION_M = 10.0
MAX_ABS_VELOCITY_M_PER_S = 100.0
MAX_FORCE_LIMIT_N = 1000.0
MAX_RATE_HZ = 20_000.0
MAX_SEQ = 2**63 - 1                # a sequence number is an int64 from here on (the IPC)
WORKSPACE_MARGIN_M = 0.005         # a reading this far past the hello's workspace is noise
JUMP_NOISE_M = 0.002               # sensor noise allowed between samples of one instant
REANCHOR_SAMPLES = 3               # this many agreeing samples after a jump: a real re-homing
INSIDE_BOX_STEP_M = 0.01           # a hand may arrive this deep in the box (one allowed step)
MAX_TOKEN_CHARS = 1024
MAX_NAME_CHARS = 128


class DeviceMessageError(CohapticError, ValueError):
    """A ``/ws/device`` message was rejected; ``reason`` is one of :data:`REJECT_REASONS`."""

    def __init__(self, reason: str, detail: str) -> None:
        assert reason in REJECT_REASONS, reason
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}")



@dataclass(frozen=True)
class Hello:
    """Device -> site, first frame: who the device is and what it can do."""

    token: str
    name: str
    dof: int
    workspace_m: tuple[Vec3, Vec3]      # (min corner, max corner)
    max_force_n: float
    rate_hz: float
    type: str = "hello"


@dataclass(frozen=True)
class Welcome:
    """Site -> device: accepted. ``max_force_n`` is the effective limit (min of device and session)."""

    site: int
    control_period_s: float
    max_force_n: float
    type: str = "welcome"


@dataclass(frozen=True)
class Sample:
    """Device -> site: one position reading; ``velocity_m_per_s`` is None if the device
    does not measure it (the site then differentiates and filters)."""

    seq: int
    t_s: float
    position_m: Vec3
    velocity_m_per_s: Vec3 | None = None
    type: str = "sample"


@dataclass(frozen=True)
class Force:
    """Site -> device: the force to render; ``seq``/``t_s`` echo the newest sample used."""

    seq: int
    t_s: float
    force_n: Vec3
    type: str = "force"


DeviceMessage = Hello | Sample
SiteMessage = Welcome | Force


# --------------------------------------------------------------------------- field checks
def _field(obj: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in obj:
        raise DeviceMessageError("field", f"{where}: missing field {key!r}")
    return obj[key]


def _number(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DeviceMessageError("field", f"{name} must be a number, got {value!r}")
    try:
        x = float(value)
    except OverflowError:              # a JSON integer of hundreds of digits
        raise DeviceMessageError("range", f"{name} is an integer too large for a float") from None
    if not math.isfinite(x):
        raise DeviceMessageError("non_finite", f"{name} is {value!r}")
    return x


def _bounded(value: Any, name: str, low: float, high: float) -> float:
    x = _number(value, name)
    if not low <= x <= high:
        raise DeviceMessageError("range", f"{name} = {x:g} outside [{low:g}, {high:g}]")
    return x


def _integer(value: Any, name: str, low: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise DeviceMessageError("field", f"{name} must be an integer, got {value!r}")
    if value < low:
        raise DeviceMessageError("range", f"{name} = {value} must be >= {low}")
    if value > MAX_SEQ:
        raise DeviceMessageError("range", f"{name} has {len(str(value))} digits; at most {MAX_SEQ}")
    return value


def _vec3(value: Any, name: str, bound: float) -> Vec3:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise DeviceMessageError("field", f"{name} must be a list of 3 numbers, got {value!r}")
    x, y, z = (_bounded(c, f"{name}[{i}]", -bound, bound) for i, c in enumerate(value))
    return (x, y, z)


def _string(value: Any, name: str, max_chars: int) -> str:
    if not isinstance(value, str):
        raise DeviceMessageError("field", f"{name} must be a string, got {type(value).__name__}")
    if len(value) > max_chars:
        raise DeviceMessageError("size", f"{name} longer than {max_chars} characters")
    return value


def _no_extra(obj: Mapping[str, Any], allowed: set[str], where: str) -> None:
    """Unknown keys are rejected: a typo (``positions_m``) must not pass as 'absent'."""
    extra = sorted(set(obj) - allowed - {"type"})
    if extra:
        raise DeviceMessageError("field", f"{where}: unknown field(s) {', '.join(extra)}")


# --------------------------------------------------------------------------- per-type parsers
def _hello(obj: Mapping[str, Any]) -> Hello:
    _no_extra(obj, {"token", "name", "dof", "workspace_m", "max_force_n", "rate_hz"}, "hello")
    dof = _integer(_field(obj, "dof", "hello"), "dof")
    if dof not in (2, 3):
        raise DeviceMessageError("range", f"dof must be 2 or 3, got {dof}")
    ws = _field(obj, "workspace_m", "hello")
    if not isinstance(ws, (list, tuple)) or len(ws) != 2:
        raise DeviceMessageError("field", "workspace_m must be [[xmin,ymin,zmin],[xmax,ymax,zmax]]")
    low = _vec3(ws[0], "workspace_m[0]", MAX_ABS_POSITION_M)
    high = _vec3(ws[1], "workspace_m[1]", MAX_ABS_POSITION_M)
    if any(lo > hi for lo, hi in zip(low, high)):
        raise DeviceMessageError("range", f"workspace_m min {low} exceeds max {high}")
    return Hello(
        token=_string(_field(obj, "token", "hello"), "token", MAX_TOKEN_CHARS),
        name=_string(_field(obj, "name", "hello"), "name", MAX_NAME_CHARS),
        dof=dof,
        workspace_m=(low, high),
        max_force_n=_bounded(_field(obj, "max_force_n", "hello"), "max_force_n", 0.0, MAX_FORCE_LIMIT_N),
        rate_hz=_bounded(_field(obj, "rate_hz", "hello"), "rate_hz", 1.0, MAX_RATE_HZ),
    )


def _sample(obj: Mapping[str, Any]) -> Sample:
    _no_extra(obj, {"seq", "t_s", "position_m", "velocity_m_per_s"}, "sample")
    for key, value in obj.items():
        if value is None:          # docs/device-protocol.md: left out, never sent as null
            raise DeviceMessageError("null", f"{key} is null (leave an optional field out)")
    velocity = obj.get("velocity_m_per_s")
    return Sample(
        seq=_integer(_field(obj, "seq", "sample"), "seq"),
        t_s=_number(_field(obj, "t_s", "sample"), "t_s"),
        position_m=_vec3(_field(obj, "position_m", "sample"), "position_m", MAX_ABS_POSITION_M),
        velocity_m_per_s=None if velocity is None
        else _vec3(velocity, "velocity_m_per_s", MAX_ABS_VELOCITY_M_PER_S),
    )


def _welcome(obj: Mapping[str, Any]) -> Welcome:
    _no_extra(obj, {"site", "control_period_s", "max_force_n"}, "welcome")
    return Welcome(
        site=_integer(_field(obj, "site", "welcome"), "site"),
        control_period_s=_bounded(_field(obj, "control_period_s", "welcome"),
                                  "control_period_s", 1e-5, 1.0),
        max_force_n=_bounded(_field(obj, "max_force_n", "welcome"), "max_force_n", 0.0, MAX_FORCE_LIMIT_N),
    )


def _force(obj: Mapping[str, Any]) -> Force:
    _no_extra(obj, {"seq", "t_s", "force_n"}, "force")
    return Force(
        seq=_integer(_field(obj, "seq", "force"), "seq"),
        t_s=_number(_field(obj, "t_s", "force"), "t_s"),
        force_n=_vec3(_field(obj, "force_n", "force"), "force_n", MAX_FORCE_LIMIT_N),
    )


_DEVICE_PARSERS = {"hello": _hello, "sample": _sample}
_SITE_PARSERS = {"welcome": _welcome, "force": _force}


def _decode(text: str | bytes, parsers: Mapping[str, Any]) -> Any:
    if len(text) > MAX_FRAME_BYTES:
        raise DeviceMessageError("size", f"frame of {len(text)} bytes exceeds {MAX_FRAME_BYTES}")
    try:
        # NaN/Infinity literals are non-standard JSON; map them to a clear 'non_finite'.
        obj = json.loads(text, parse_constant=_reject_constant)
    except DeviceMessageError:
        raise
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        raise DeviceMessageError("json", f"not valid JSON: {str(exc)[:200]}") from None
    if not isinstance(obj, dict):
        raise DeviceMessageError("type", f"a message must be a JSON object, got {type(obj).__name__}")
    kind = obj.get("type")
    parser = parsers.get(kind) if isinstance(kind, str) else None
    if parser is None:
        raise DeviceMessageError("type", f"unexpected message type {kind!r}; expected one of "
                                 f"{', '.join(parsers)}")
    return parser(obj)


def _reject_constant(name: str) -> float:
    raise DeviceMessageError("non_finite", f"{name} is not a finite number")


def parse_device_message(text: str | bytes) -> DeviceMessage:
    """Parse and validate one device -> site frame (``hello`` or ``sample``)."""
    return _decode(text, _DEVICE_PARSERS)


def parse_site_message(text: str | bytes) -> SiteMessage:
    """Parse and validate one site -> device frame (``welcome`` or ``force``)."""
    return _decode(text, _SITE_PARSERS)


# --------------------------------------------------------------------------- plausibility
class SampleGate:
    """Checks each sample of one connection against its hello's workspace and a plausible
    speed: a well-formed sample can still be a teleport (1 m jumps at 1 kHz threw the box
    metres away and split the mesh). A sample must be reachable from the last accepted
    one at the plausible speed; a genuine discontinuity (a re-homed device) is accepted
    once :data:`REANCHOR_SAMPLES` samples in a row agree with each other, so it costs a
    few samples, while a stream of jumps is refused whole (and the force then ramps out
    on stale data)."""

    def __init__(self, workspace_m: tuple[Vec3, Vec3], max_speed_m_per_s: float,
                 margin_m: float = WORKSPACE_MARGIN_M) -> None:
        lo, hi = workspace_m
        self.lo = tuple(c - margin_m for c in lo)
        self.hi = tuple(c + margin_m for c in hi)
        self.max_speed_m_per_s = max_speed_m_per_s
        self.accepted: tuple[float, float, Vec3] | None = None   # (device t, received t, pos)
        self._prev: tuple[float, float, Vec3] | None = None      # the last received
        self._agreeing = 0
        self.reanchors = 0

    def _reachable(self, frm: tuple[float, float, Vec3], t_s: float, rx_s: float, p: Vec3) -> bool:
        """``p`` at ``t_s`` is reachable from ``frm`` at the plausible speed. The time is
        the device's, but never more than what the site saw pass (plus 0.1 s of
        buffering), so a forged clock cannot excuse a jump."""
        t0, r0, p0 = frm
        dt = min(t_s - t0, rx_s - r0 + 0.1)
        return math.dist(p, p0) <= self.max_speed_m_per_s * max(dt, 0.0) + JUMP_NOISE_M

    def check(self, sample: Sample, received_s: float,
              box: tuple[Vec3, Vec3] | None = None) -> None:
        """Raise :class:`DeviceMessageError` (``workspace``, ``jump`` or ``inside_box``) if
        implausible. ``box`` is (centre, half extents) of this site's box now: no sample
        may take the hand more than :data:`INSIDE_BOX_STEP_M` deeper into it than the last
        accepted one was (both against the box as it is now, so the box's own motion does
        not count), and a first sample or a re-homed device's no deeper than that from
        outside (on a face is fine: every scenario's hand starts there)."""
        p, t = sample.position_m, sample.t_s
        prev, self._prev = self._prev, (t, received_s, p)
        if not all(self.lo[a] <= p[a] <= self.hi[a] for a in range(3)):
            self._agreeing = 0
            raise DeviceMessageError("workspace", f"position {p} m is outside the hello's "
                                     f"workspace {self.lo}..{self.hi}")
        if self.accepted is not None and not self._reachable(self.accepted, t, received_s, p):
            agrees = prev is not None and self._reachable(prev, t, received_s, p)
            self._agreeing = self._agreeing + 1 if agrees else 0
            if self._agreeing < REANCHOR_SAMPLES:
                raise DeviceMessageError("jump", f"{math.dist(p, self.accepted[2]):.3g} m from the "
                                         f"last accepted sample: faster than "
                                         f"{self.max_speed_m_per_s:g} m/s")
            self._check_depth(p, None, box)
            self.reanchors += 1
        else:
            self._check_depth(p, None if self.accepted is None else self.accepted[2], box)
        self._agreeing = 0
        self.accepted = (t, received_s, p)

    def _check_depth(self, p: Vec3, frm: Vec3 | None, box: tuple[Vec3, Vec3] | None) -> None:
        """``p`` no more than one step deeper in ``box`` than ``frm`` (None: outside)."""
        if box is None:
            return
        depth = inside_box_depth_m(p, box)
        was = max(inside_box_depth_m(frm, box), 0.0) if frm is not None else 0.0
        if depth > was + INSIDE_BOX_STEP_M:
            self._agreeing = 0
            raise DeviceMessageError("inside_box", f"position {p} m puts the hand {depth * 1e3:.3g} mm "
                                     f"inside the box, more than {INSIDE_BOX_STEP_M * 1e3:g} mm "
                                     f"deeper than {'it was' if frm is not None else 'outside'}")


def inside_box_depth_m(p: Vec3, box: tuple[Vec3, Vec3]) -> float:
    """How deep ``p`` is inside the axis-aligned box (centre, half extents): the distance
    to its nearest face, positive inside, zero on a face, negative outside."""
    c, h = box
    return min(h[a] - abs(p[a] - c[a]) for a in range(3))


# --------------------------------------------------------------------------- encoders
def _dumps(obj: dict[str, Any]) -> str:
    # allow_nan=False: a NaN must fail here, at the sender, not at the peer.
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False)
    except ValueError as exc:
        raise DeviceMessageError("non_finite", f"cannot encode {obj.get('type')}: {exc}") from None


def _list3(v: Any) -> list[float]:
    return [float(v[0]), float(v[1]), float(v[2])]


def encode_hello(*, token: str, name: str, dof: int, workspace_m: Any,
                 max_force_n: float, rate_hz: float) -> str:
    """The device's ``hello`` (token, name, DOF, workspace, force limit, rate)."""
    return _dumps({"type": "hello", "token": token, "name": name, "dof": int(dof),
                   "workspace_m": [_list3(workspace_m[0]), _list3(workspace_m[1])],
                   "max_force_n": float(max_force_n), "rate_hz": float(rate_hz)})


def encode_welcome(*, site: int, control_period_s: float, max_force_n: float) -> str:
    """The site's ``welcome`` (site id, control period, force limit)."""
    return _dumps({"type": "welcome", "site": int(site),
                   "control_period_s": float(control_period_s), "max_force_n": float(max_force_n)})


def encode_sample(*, seq: int, t_s: float, position_m: Any, velocity_m_per_s: Any = None) -> str:
    """One position sample (velocity optional)."""
    obj: dict[str, Any] = {"type": "sample", "seq": int(seq), "t_s": float(t_s),
                           "position_m": _list3(position_m)}
    if velocity_m_per_s is not None:
        obj["velocity_m_per_s"] = _list3(velocity_m_per_s)
    return _dumps(obj)


def encode_force(*, seq: int, t_s: float, force_n: Any) -> str:
    """The force to render, echoing the newest sample's seq and time."""
    return _dumps({"type": "force", "seq": int(seq), "t_s": float(t_s), "force_n": _list3(force_n)})
