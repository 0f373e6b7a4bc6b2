"""What a simulated person does with the device: behaviours by name.

Every behaviour implements the engine's :class:`cohaptic.engine.users.Behaviour` protocol
(``command(t_s) -> HandCommand``) and drives the engine's :class:`SimulatedHand`, so a
client process and the simulator share one hand model. Names:

* the engine's scenarios (``push-together``, ``push-to-wall``, ``single-push``,
  ``hands-off``): the very behaviours :mod:`cohaptic.engine.scenarios` gives each site;
* ``sine``: a periodic reach along one direction;
* ``reach``: minimum-jerk point-to-point reaches through targets, with dwells (Flash &
  Hogan 1985: the standard model of unconstrained human arm movement);
* ``replay``: play back a recorded trace (CSV ``t_s,x_m,y_m,z_m[,fx_n,fy_n,fz_n]``);
* ``script``: a TOML sequence of ``hold``, ``reach``, ``sine`` and ``push`` steps.
"""

from __future__ import annotations

import bisect
import csv
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from cohaptic.engine.errors import CohapticError
from cohaptic.engine.scenarios import SCENARIOS, STANDOFF_M, face_contact, make_behaviours, min_jerk
from cohaptic.engine.scenarios import rest_position as engine_rest_position
from cohaptic.engine.session import Session
from cohaptic.engine.users import ZERO3, Behaviour, HandCommand, Vec3, hold

__all__ = [
    "BEHAVIOURS",
    "BehaviourError",
    "Sine",
    "Reach",
    "Replay",
    "Script",
    "load_replay",
    "load_script",
    "make_behaviour",
    "rest_position",
]

BEHAVIOURS = SCENARIOS + ("sine", "reach", "replay", "script", "hold")


class BehaviourError(CohapticError, ValueError):
    """A behaviour name, trace or script is invalid; the message says which and why."""


def _v(x: Sequence[float]) -> Vec3:
    return (float(x[0]), float(x[1]), float(x[2]))


def _add(a: Sequence[float], b: Sequence[float], k: float = 1.0) -> Vec3:
    return (a[0] + k * b[0], a[1] + k * b[1], a[2] + k * b[2])


# --------------------------------------------------------------------------- sine
@dataclass(frozen=True)
class Sine:
    """Intent ``centre + amplitude * sin(2 pi f t)``: a periodic reach along one direction."""

    centre_m: Vec3
    amplitude_m: Vec3
    frequency_hz: float = 0.5

    def command(self, t_s: float) -> HandCommand:
        """The hand's intent at ``t_s``: a sine about the start."""
        w = 2.0 * math.pi * self.frequency_hz
        s, c = math.sin(w * t_s), math.cos(w * t_s)
        return HandCommand(_add(self.centre_m, self.amplitude_m, s), _add(ZERO3, self.amplitude_m, w * c))


# --------------------------------------------------------------------------- reach
@dataclass(frozen=True)
class Reach:
    """Minimum-jerk reaches start -> targets[0] -> targets[1] ..., each ``move_s`` long
    and followed by a ``dwell_s`` hold; with ``repeat`` the tour returns to the start."""

    start_m: Vec3
    targets_m: tuple[Vec3, ...]
    move_s: float = 0.8
    dwell_s: float = 0.4
    repeat: bool = True

    def __post_init__(self) -> None:
        if not self.targets_m:
            raise BehaviourError("reach needs at least one target")
        if self.move_s <= 0 or self.dwell_s < 0:
            raise BehaviourError("reach needs move_s > 0 and dwell_s >= 0")

    def _points(self) -> tuple[Vec3, ...]:
        return (self.start_m,) + self.targets_m + ((self.start_m,) if self.repeat else ())

    def command(self, t_s: float) -> HandCommand:
        """The hand's intent at ``t_s``: minimum-jerk reaches with dwells."""
        pts = self._points()
        leg_s = self.move_s + self.dwell_s
        n_legs = len(pts) - 1
        if self.repeat:
            t_s = math.fmod(max(t_s, 0.0), n_legs * leg_s)
        k = int(max(t_s, 0.0) // leg_s)
        if k >= n_legs:
            return HandCommand(pts[-1])
        a, b = pts[k], pts[k + 1]
        s, ds = min_jerk((t_s - k * leg_s) / self.move_s)
        d = (b[0] - a[0], b[1] - a[1], b[2] - a[2])
        return HandCommand(_add(a, d, s), _add(ZERO3, d, ds / self.move_s))


# --------------------------------------------------------------------------- replay
@dataclass(frozen=True)
class Replay:
    """A recorded trace, linearly interpolated; ``loop`` repeats it."""

    times_s: tuple[float, ...]
    positions_m: tuple[Vec3, ...]
    forces_n: tuple[Vec3, ...] | None = None
    loop: bool = False

    def __post_init__(self) -> None:
        if len(self.times_s) < 2 or len(self.positions_m) != len(self.times_s):
            raise BehaviourError("a replay trace needs at least 2 rows")
        if any(b <= a for a, b in zip(self.times_s, self.times_s[1:])):
            raise BehaviourError("replay trace times must increase strictly")

    def command(self, t_s: float) -> HandCommand:
        """The recorded trajectory at ``t_s`` (interpolated; looped if asked)."""
        ts = self.times_s
        t = ts[0] + math.fmod(t_s, ts[-1] - ts[0]) if self.loop else ts[0] + t_s
        if t >= ts[-1]:
            return HandCommand(self.positions_m[-1], ZERO3, self.forces_n[-1] if self.forces_n else ZERO3)
        k = max(0, min(bisect.bisect_right(ts, t) - 1, len(ts) - 2))
        span = ts[k + 1] - ts[k]
        u = (t - ts[k]) / span
        a, b = self.positions_m[k], self.positions_m[k + 1]
        d = (b[0] - a[0], b[1] - a[1], b[2] - a[2])
        force = ZERO3
        if self.forces_n:
            fa, fb = self.forces_n[k], self.forces_n[k + 1]
            force = _add(fa, (fb[0] - fa[0], fb[1] - fa[1], fb[2] - fa[2]), u)
        return HandCommand(_add(a, d, u), _add(ZERO3, d, 1.0 / span), force)


def _hip_columns(header: Sequence[str], site_id: int | None) -> tuple[str, str, str] | None:
    """The HIP columns of an engine/site trace (``hip{i}_x_m``...) for ``site_id`` (or the
    first site in the trace)."""
    sites = [c[3:-4] for c in header if c.startswith("hip") and c.endswith("_x_m")]
    if not sites:
        return None
    i = str(site_id) if site_id is not None and str(site_id) in sites else sites[0]
    return (f"hip{i}_x_m", f"hip{i}_y_m", f"hip{i}_z_m")


def load_replay(path: str | Path, *, loop: bool = False, site_id: int | None = None) -> Replay:
    """A :class:`Replay` from a CSV with a header ``t_s,x_m,y_m,z_m`` (and optionally
    ``fx_n,fy_n,fz_n``: the exogenous push recorded with it), or from a trace written by
    ``cohaptic simulate``/the site recorder, whose ``hip{site_id}_*`` columns are replayed
    as the intent (its forces were rendered *to* the user, so they are not replayed)."""
    p = Path(path)
    try:
        rows = list(csv.DictReader(p.read_text().splitlines()))
    except FileNotFoundError:
        raise BehaviourError(f"no replay trace {str(p)!r}") from None
    header = list(rows[0]) if rows else []
    cols = ("x_m", "y_m", "z_m") if all(c in header for c in ("x_m", "y_m", "z_m")) \
        else _hip_columns(header, site_id)
    if "t_s" not in header or cols is None:
        raise BehaviourError(f"{p}: a replay CSV needs columns t_s,x_m,y_m,z_m "
                             "(or an engine trace with hip<i>_x_m...)")
    has_force = cols[0] == "x_m" and all(c in header for c in ("fx_n", "fy_n", "fz_n"))
    try:
        times = tuple(float(r["t_s"]) for r in rows)
        pos = tuple(_v([float(r[cols[0]]), float(r[cols[1]]), float(r[cols[2]])]) for r in rows)
        forces = tuple(_v([float(r["fx_n"]), float(r["fy_n"]), float(r["fz_n"])]) for r in rows) \
            if has_force else None
    except (TypeError, ValueError) as exc:
        raise BehaviourError(f"{p}: bad number in replay trace: {exc}") from None
    if not all(math.isfinite(c) for row in pos for c in row) or not all(map(math.isfinite, times)):
        raise BehaviourError(f"{p}: non-finite value in replay trace")
    return Replay(tuple(t - times[0] for t in times), pos, forces, loop)


# --------------------------------------------------------------------------- script
@dataclass(frozen=True)
class Step:
    """One step of a script: from ``start_m`` for ``duration_s``."""

    kind: str                 # hold | reach | sine | push
    start_s: float
    duration_s: float
    start_m: Vec3
    end_m: Vec3
    amplitude_m: Vec3
    frequency_hz: float
    force_from_n: Vec3
    force_to_n: Vec3
    ramp_s: float

    def command(self, t_s: float) -> HandCommand:
        """A minimum-jerk ramp to the step, then held (or the sine on it)."""
        tau = t_s - self.start_s
        s, ds = min_jerk(tau / self.ramp_s) if self.ramp_s > 0 else (1.0, 0.0)
        df = (self.force_to_n[0] - self.force_from_n[0], self.force_to_n[1] - self.force_from_n[1],
              self.force_to_n[2] - self.force_from_n[2])
        force = _add(self.force_from_n, df, s)
        if self.kind == "reach":
            s, ds = min_jerk(tau / self.duration_s)
            d = (self.end_m[0] - self.start_m[0], self.end_m[1] - self.start_m[1],
                 self.end_m[2] - self.start_m[2])
            return HandCommand(_add(self.start_m, d, s), _add(ZERO3, d, ds / self.duration_s), force)
        if self.kind == "sine":
            w = 2.0 * math.pi * self.frequency_hz
            return HandCommand(_add(self.start_m, self.amplitude_m, math.sin(w * tau)),
                               _add(ZERO3, self.amplitude_m, w * math.cos(w * tau)), force)
        return HandCommand(self.start_m, ZERO3, force)


@dataclass(frozen=True)
class Script:
    """A sequence of steps, optionally repeated."""

    steps: tuple[Step, ...]
    repeat: bool = False

    @property
    def duration_s(self) -> float:
        """The script's length: the end of its last step (s)."""
        last = self.steps[-1]
        return last.start_s + last.duration_s

    def command(self, t_s: float) -> HandCommand:
        """The command of the step active at ``t_s`` (repeating if asked)."""
        if self.repeat:
            t_s = math.fmod(max(t_s, 0.0), self.duration_s)
        starts = [s.start_s for s in self.steps]
        k = max(0, bisect.bisect_right(starts, t_s) - 1)
        step = self.steps[k]
        if t_s >= self.duration_s:
            return HandCommand(step.end_m, ZERO3, step.force_to_n)
        return step.command(t_s)


_STEP_KEYS = {"kind", "duration_s", "to_m", "by_m", "amplitude_m", "frequency_hz", "force_n", "ramp_s"}


def _script_vec(where: str, value: Any) -> Vec3:
    if not isinstance(value, list) or len(value) != 3 or any(
            isinstance(c, bool) or not isinstance(c, (int, float)) or not math.isfinite(c) for c in value):
        raise BehaviourError(f"{where}: must be a list of 3 finite numbers, got {value!r}")
    return _v(value)


def parse_script(doc: dict[str, Any], start_m: Sequence[float]) -> Script:
    """Steps from ``[[step]]`` tables; positions are absolute (``to_m``) or relative to the
    previous step's end (``by_m``); ``force_n`` is the exogenous push, blended in over
    ``ramp_s`` (default 0.2 s) from the previous step's."""
    raw = doc.get("step")
    if not isinstance(raw, list) or not raw:
        raise BehaviourError("a script needs at least one [[step]] table")
    unknown = set(doc) - {"step", "repeat"}
    if unknown:
        raise BehaviourError(f"script: unknown key(s) {', '.join(sorted(unknown))}")
    steps: list[Step] = []
    pos, force, t = _v(start_m), ZERO3, 0.0
    for k, table in enumerate(raw):
        where = f"step {k + 1}"
        extra = set(table) - _STEP_KEYS
        if extra:
            raise BehaviourError(f"{where}: unknown key(s) {', '.join(sorted(extra))}")
        kind = table.get("kind", "hold")
        if kind not in ("hold", "reach", "sine", "push"):
            raise BehaviourError(f"{where}: kind must be hold, reach, sine or push, got {kind!r}")
        duration = table.get("duration_s")
        if isinstance(duration, bool) or not isinstance(duration, (int, float)) or not duration > 0:
            raise BehaviourError(f"{where}: duration_s must be a number > 0, got {duration!r}")
        end = pos
        if "to_m" in table:
            end = _script_vec(f"{where}.to_m", table["to_m"])
        elif "by_m" in table:
            end = _add(pos, _script_vec(f"{where}.by_m", table["by_m"]))
        if kind != "reach" and end != pos:
            raise BehaviourError(f"{where}: only a reach moves the hand (to_m/by_m)")
        new_force = _script_vec(f"{where}.force_n", table["force_n"]) if "force_n" in table else force
        steps.append(Step(
            kind=kind, start_s=t, duration_s=float(duration), start_m=pos, end_m=end,
            amplitude_m=_script_vec(f"{where}.amplitude_m", table.get("amplitude_m", [0.02, 0, 0])),
            frequency_hz=float(table.get("frequency_hz", 0.5)),
            force_from_n=force, force_to_n=new_force, ramp_s=float(table.get("ramp_s", 0.2)),
        ))
        pos, force, t = end, new_force, t + float(duration)
    return Script(tuple(steps), bool(doc.get("repeat", False)))


def load_script(path: str | Path, start_m: Sequence[float]) -> Script:
    """Load a behaviour script (TOML) starting at ``start_m``; BehaviourError names the field."""
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise BehaviourError(f"no script file {str(p)!r}") from None
    except tomllib.TOMLDecodeError as exc:
        raise BehaviourError(f"{p}: not valid TOML: {exc}") from None
    return parse_script(doc, start_m)


# --------------------------------------------------------------------------- by name
def rest_position(session: Session | None, site_id: int | None) -> Vec3:
    """Where a free-moving hand rests: off its face of the box by the stand-off (so it
    does not start inside the box), or the origin when no session is known."""
    if session is None or site_id is None or site_id not in session.site_ids:
        return ZERO3
    return engine_rest_position(session, site_id)


def _toward_box(session: Session | None, site_id: int | None, reach_m: float) -> Vec3:
    if session is None or site_id is None or site_id not in session.site_ids:
        return (reach_m, 0.0, 0.0)
    return _add(ZERO3, face_contact(session, site_id).normal, reach_m)


def make_behaviour(name: str, *, session: Session | None = None, site_id: int | None = None,
                   start_m: Sequence[float] | None = None, trace: str | Path | None = None,
                   script: str | Path | None = None, frequency_hz: float = 0.5) -> Behaviour:
    """The behaviour called ``name`` for ``site_id`` of ``session``.

    Scenario names need the session (they are the engine's own behaviours). ``sine`` and
    ``reach`` move along the site's face normal, from the rest position to just past the
    face, so that a demo hand repeatedly touches and pushes the box.
    """
    start = _v(start_m) if start_m is not None else rest_position(session, site_id)
    if name in SCENARIOS:
        if session is None or site_id is None:
            raise BehaviourError(f"behaviour {name!r} is a scenario: it needs the session and site")
        try:
            return make_behaviours(name, session)[site_id]
        except KeyError:
            raise BehaviourError(f"site {site_id} is not in session {session.name!r}") from None
    stroke = STANDOFF_M + 0.005              # from rest to 5 mm into the box face
    if name == "hold":
        return hold(start)
    if name == "sine":
        half = _toward_box(session, site_id, stroke / 2.0)
        return Sine(_add(start, half), half, frequency_hz)
    if name == "reach":
        d = _toward_box(session, site_id, stroke)
        side = (d[1], -d[0], 0.0)            # a second target across the face
        return Reach(start, (_add(start, d), _add(_add(start, d, 0.5), side, 0.3)))
    if name == "replay":
        if trace is None:
            raise BehaviourError("behaviour 'replay' needs a trace CSV (--trace FILE)")
        return load_replay(trace, loop=True, site_id=site_id)
    if name == "script":
        if script is None:
            raise BehaviourError("behaviour 'script' needs a TOML script (--script FILE)")
        return load_script(script, start)
    raise BehaviourError(f"unknown behaviour {name!r}; choose one of {', '.join(BEHAVIOURS)}")
