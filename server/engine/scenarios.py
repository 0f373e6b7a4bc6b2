"""Scenarios: what the simulated people do (the experiments of Ch 7.2 and 8.4).

Each user touches the box on one face and pushes along its inward normal. A behaviour is
three smooth paths, minimum-jerk between keyframes (the standard model of point-to-point
arm movement, Flash & Hogan 1985): the planned box position (the arm impedance pulls the
hand along it), the push force along the normal (the thesis's exogenous force f_h), and a
stand-off distance (hands leave the box backwards). Faces and partners: ``docs/engine.md``.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

from .min_jerk import min_jerk
from .session import Session
from .users import Behaviour, HandCommand, Vec3

__all__ = [
    "SCENARIOS",
    "DEFAULT_DURATION_S",
    "Keyframes",
    "FaceContact",
    "ScriptedBehaviour",
    "make_behaviours",
    "face_contact",
    "rest_position",
    "min_jerk",
]

SCENARIOS = ("push-together", "push-to-wall", "single-push", "hands-off")
DEFAULT_DURATION_S = {"push-together": 12.0, "push-to-wall": 12.0, "single-push": 6.0,
                      "hands-off": 8.0}

PUSH_N = 1.0           # a deliberate push (of the order of Fig 7.4's user forces)
LIGHT_TOUCH_N = 0.3    # keeps contact without driving the box
AMPLITUDE_M = 0.015    # push-together: the box travels between ±15 mm
STANDOFF_M = 0.03      # how far a hand withdraws from the face when it lets go


@dataclass(frozen=True)
class Keyframes:
    """A scalar path through (time, value) keyframes, minimum-jerk between them.

    Before the first keyframe it holds the first value, after the last the last value;
    with ``period_s`` it repeats (the keyframes must then start and end on one value).
    """

    times_s: tuple[float, ...]
    values: tuple[float, ...]
    period_s: float | None = None

    @staticmethod
    def of(*points: tuple[float, float], period_s: float | None = None) -> "Keyframes":
        """Keyframes from (time, value) points, optionally repeating every ``period_s``."""
        times = tuple(float(t) for t, _ in points)
        if any(b < a for a, b in zip(times, times[1:])):
            raise ValueError("keyframe times must not decrease")
        return Keyframes(times, tuple(float(v) for _, v in points), period_s)

    def at(self, t_s: float) -> tuple[float, float]:
        """(value, rate of change) at ``t_s``."""
        ts, vs = self.times_s, self.values
        if len(ts) == 1:
            return vs[0], 0.0
        if self.period_s:
            t_s = math.fmod(t_s, self.period_s)
        if t_s <= ts[0]:
            return vs[0], 0.0
        if t_s >= ts[-1]:
            return vs[-1], 0.0
        k = bisect.bisect_right(ts, t_s)
        t_a, v_a = ts[k - 1], vs[k - 1]
        dv = vs[k] - v_a
        if dv == 0.0:
            return v_a, 0.0
        span = ts[k] - t_a
        s, ds = min_jerk((t_s - t_a) / span)
        return v_a + s * dv, ds * dv / span


@dataclass(frozen=True)
class FaceContact:
    """Where a user touches the box: a point on a face (relative to the box centre) and
    the inward normal along which they push."""

    offset_m: Vec3
    normal: Vec3


@dataclass(frozen=True)
class ScriptedBehaviour:
    """A user following a planned box path along ``axis``, pushing and standing off."""

    start_m: Vec3                 # box centre at t = 0
    contact: FaceContact
    axis: int                     # axis along which the planned box path moves
    box_path: Keyframes           # planned box displacement along ``axis``
    push_n: Keyframes             # push force along the inward normal
    standoff_m: Keyframes         # distance of the hand back from the face

    def command(self, t_s: float) -> HandCommand:
        """The person's command at ``t_s``: the box path, the push and the standoff."""
        d, dd = self.box_path.at(t_s)
        push, _ = self.push_n.at(t_s)
        s, ds = self.standoff_m.at(t_s)
        n, c, x0 = self.contact.normal, self.contact.offset_m, self.start_m
        px, py, pz = x0[0] + c[0] - n[0] * s, x0[1] + c[1] - n[1] * s, x0[2] + c[2] - n[2] * s
        vx, vy, vz = -n[0] * ds, -n[1] * ds, -n[2] * ds
        if self.axis == 0:
            px += d; vx += dd
        elif self.axis == 1:
            py += d; vy += dd
        else:
            pz += d; vz += dd
        return HandCommand((px, py, pz), (vx, vy, vz), (n[0] * push, n[1] * push, n[2] * push))


# --------------------------------------------------------------------------- geometry
_FACES: tuple[tuple[int, float], ...] = ((1, -1.0), (1, 1.0), (0, -1.0), (0, 1.0))


def face_contact(session: Session, site_id: int, *, top_only: bool = False) -> FaceContact:
    """The face and point where ``site_id`` touches the box.

    ``top_only`` puts every user on the +y face (side by side along x), pushing toward
    the wall below (push-to-wall).
    """
    k = session.site_ids.index(site_id)
    hx, hy, hz = session.box.half_extents_m
    half = (hx, hy, hz)
    if top_only:
        n_users = len(session.site_ids)
        x = 0.0 if n_users == 1 else (-0.5 + k / (n_users - 1)) * hx
        return FaceContact((x, hy, 0.0), (0.0, -1.0, 0.0))
    axis, side = _FACES[k % 4]
    offset = [0.0, 0.0, 0.0]
    offset[axis] = side * half[axis]
    lap = k // 4                                   # 5th user and on: beside the first ones
    other = 0 if axis == 1 else 1
    offset[other] = ((lap + 1) // 2) * (0.4 if lap % 2 else -0.4) * half[other]
    normal = [0.0, 0.0, 0.0]
    normal[axis] = -side
    return FaceContact((offset[0], offset[1], offset[2]), (normal[0], normal[1], normal[2]))


def _has_partner(session: Session, site_id: int) -> bool:
    """Is some other user on the opposite face (so a push has something to push on)?"""
    mine = face_contact(session, site_id)
    for other in session.site_ids:
        if other != site_id:
            n = face_contact(session, other).normal
            if all(abs(n[a] + mine.normal[a]) < 1e-12 for a in range(3)):
                return True
    return False


# --------------------------------------------------------------------------- scenarios
def _push_together(session: Session, site_id: int) -> ScriptedBehaviour:
    """Opposite users move the box toward each other in turns (Fig 7.4, 8.6): the user
    whose turn it is pushes (PUSH_N), the other keeps a light touch and yields."""
    a, p, light = AMPLITUDE_M, PUSH_N, LIGHT_TOUCH_N
    normal = face_contact(session, site_id).normal
    if not _has_partner(session, site_id):
        push = Keyframes.of((0, 0), (0.3, light))
    elif normal[1] > 0:      # on the -y face: leads the moves toward +y
        push = Keyframes.of((0, light), (0.5, light), (0.8, p), (1.3, p), (1.6, light),
                            (4.5, light), (4.8, p), (5.3, p), (5.6, light), (6.0, light),
                            period_s=6.0)
    else:                    # leads the move toward -y
        push = Keyframes.of((0, light), (2.0, light), (2.4, p), (3.6, p), (4.0, light),
                            (6.0, light), period_s=6.0)
    return ScriptedBehaviour(
        start_m=session.box.initial_position_m,
        contact=face_contact(session, site_id),
        axis=1,
        box_path=Keyframes.of((0, 0), (0.5, 0), (1.5, a), (2.0, a), (4.0, -a), (4.5, -a),
                              (5.5, 0), (6.0, 0), period_s=6.0),
        push_n=push,
        standoff_m=Keyframes.of((0, 0)),
    )


def _push_to_wall(session: Session, site_id: int) -> ScriptedBehaviour:
    """Users bring the box down onto the wall below and press it there in turns (Fig 7.5,
    8.7): one presses firmly while the others rest their hands on it."""
    box = session.box
    gap = box.initial_position_m[1] - box.half_extents_m[1] - session.wall.surface_y_m
    k = session.site_ids.index(site_id)
    light, firm = 0.5, 3.0
    t0 = 2.5 + 2.0 * k                       # user k presses from t0 for 1.5 s
    cycle = 2.0 * len(session.site_ids)
    press = [(0.0, 0.0), (0.3, light)]
    for start in (t0, t0 + cycle, t0 + 2 * cycle):
        press += [(start, light), (start + 0.4, firm), (start + 1.5, firm), (start + 1.9, light)]
    return ScriptedBehaviour(
        start_m=box.initial_position_m,
        contact=face_contact(session, site_id, top_only=True),
        axis=1,
        box_path=Keyframes.of((0, 0), (0.5, 0), (2.0, -gap)),
        push_n=Keyframes.of(*press),
        standoff_m=Keyframes.of((0, 0)),
    )


def _away(session: Session, site_id: int) -> ScriptedBehaviour:
    return ScriptedBehaviour(
        start_m=session.box.initial_position_m,
        contact=face_contact(session, site_id),
        axis=1,
        box_path=Keyframes.of((0, 0)),
        push_n=Keyframes.of((0, 0)),
        standoff_m=Keyframes.of((0, STANDOFF_M)),
    )


def _single_push(session: Session, site_id: int, *, travel_m: float = 0.03,
                 push_n: float = 1.5, release_s: float = 1.8) -> ScriptedBehaviour:
    if site_id != session.site_ids[0]:
        return _away(session, site_id)
    return ScriptedBehaviour(
        start_m=session.box.initial_position_m,
        contact=face_contact(session, site_id),
        axis=1,
        box_path=Keyframes.of((0, 0), (0.3, 0), (1.5, travel_m)),
        push_n=Keyframes.of((0, 0), (0.3, push_n), (release_s, push_n), (release_s + 0.1, 0)),
        standoff_m=Keyframes.of((0, 0), (release_s, 0), (release_s + 0.3, STANDOFF_M)),
    )


def _hands_off(session: Session, site_id: int) -> ScriptedBehaviour:
    """A quick shove by the first user, then everybody lets go: the copies must converge."""
    return _single_push(session, site_id, travel_m=0.02, push_n=3.0, release_s=1.0)


_BUILDERS = {
    "push-together": _push_together,
    "push-to-wall": _push_to_wall,
    "single-push": _single_push,
    "hands-off": _hands_off,
}


def make_behaviours(name: str, session: Session) -> dict[int, Behaviour]:
    """One behaviour per site for scenario ``name`` (see :data:`SCENARIOS`)."""
    try:
        build = _BUILDERS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIOS)}") from None
    return {sid: build(session, sid) for sid in session.site_ids}


def rest_position(session: Session, site_id: int) -> Vec3:
    """Where a free hand waits: off its face of the box by the stand-off, so an idle user
    never pushes the box (and a hand never starts inside it)."""
    c = face_contact(session, site_id)
    b = session.box.initial_position_m
    return (b[0] + c.offset_m[0] - c.normal[0] * STANDOFF_M,
            b[1] + c.offset_m[1] - c.normal[1] * STANDOFF_M,
            b[2] + c.offset_m[2] - c.normal[2] * STANDOFF_M)
