"""Collision detection and penalty couplers (Ch 7.1.2, eq 5.6, 7.1–7.2).

Three interactions, all penalty spring-dampers evaluated from the sampled state: the
avatar and the box in push mode (unilateral, frictionless, on the face the HIP entered
through: it pushes, never pulls) or grasp mode (the linear model's bilateral coupler), and
the box or the avatar against the wall (a half-space, the same unilateral law). At
contact onset the device gets the impulse of eq 7.1–7.2, the momentum a rigid surface
would take from the hand. Plain lists of 3 floats for the 1 kHz loop; the laws are in
``docs/engine.md`` (contact).
"""

from __future__ import annotations

__all__ = ["FaceContact", "box_face_force", "grasp_force", "wall_force", "OnsetImpulse"]


class FaceContact:
    """Contact state of one point against one box: the entry face, if touching."""

    __slots__ = ("axis", "side", "_prev_rel")

    def __init__(self) -> None:
        self.axis = -1            # -1: not in contact
        self.side = 0.0           # +1: the +axis face, -1: the -axis face
        self._prev_rel: list[float] | None = None

    @property
    def touching(self) -> bool:
        """True while the point is inside the box through a face."""
        return self.axis >= 0

    def update(self, rel: list[float], half: tuple[float, float, float]) -> bool:
        """Detect contact from the point's position relative to the box centre.

        Returns True on the tick contact begins (onset). The entry face is the one whose
        slab the point was outside of on the previous tick (deepest excursion wins); with
        no history, the face of least penetration.
        """
        prev, self._prev_rel = self._prev_rel, rel
        r0, r1, r2 = rel
        if not (-half[0] < r0 < half[0] and -half[1] < r1 < half[1] and -half[2] < r2 < half[2]):
            self.axis = -1
            return False
        if self.axis >= 0:
            return False
        ref = prev if prev is not None else rel    # came in through / nearest face
        best, best_score = 0, -1.0
        for a in range(3):
            score = abs(ref[a]) / half[a]
            if score > best_score:
                best, best_score = a, score
        self.axis = best
        self.side = 1.0 if ref[best] >= 0.0 else -1.0
        return True


def box_face_force(contact: FaceContact, hip: list[float], hip_vel: list[float],
                   box: list[float], box_vel: list[float], half: tuple[float, float, float],
                   k: float, b: float, out_on_box: list[float]) -> tuple[bool, float]:
    """Push-mode coupler: force on the box into ``out_on_box``; returns (onset, v_c).

    v_c is the approach speed along the face normal at this tick (for eq 7.2).
    """
    rel = [hip[0] - box[0], hip[1] - box[1], hip[2] - box[2]]
    onset = contact.update(rel, half)
    out_on_box[0] = out_on_box[1] = out_on_box[2] = 0.0
    a = contact.axis
    if a < 0:
        return False, 0.0
    side = contact.side
    depth = half[a] - side * rel[a]
    v_out = side * (hip_vel[a] - box_vel[a])          # > 0: the point is leaving the face
    mag = k * depth - b * v_out
    if mag > 0.0:
        out_on_box[a] = -side * mag                    # pushes the box away from the HIP
    return onset, (-v_out if v_out < 0.0 else 0.0)


def grasp_force(hip: list[float], hip_vel: list[float], box: list[float], box_vel: list[float],
                offset: tuple[float, float, float], k: float, b: float,
                out_on_box: list[float]) -> None:
    """Grasp-mode coupler (the linear model's k_ii, b_ii; eq A.7–A.8): force on the box."""
    for a in range(3):
        out_on_box[a] = k * (hip[a] - box[a] - offset[a]) + b * (hip_vel[a] - box_vel[a])


def wall_force(depth_m: float, velocity_y: float, k: float, b: float) -> float:
    """Unilateral penalty force (+y, out of the wall) for a penetration ``depth_m``."""
    if depth_m <= 0.0:
        return 0.0
    mag = k * depth_m - b * velocity_y
    return mag if mag > 0.0 else 0.0


class OnsetImpulse:
    """The contact-onset impulse of eq 7.1–7.2 for one device.

    ``trigger`` arms it with F = m_h·v_c/(T_c·N_c) along a unit direction; ``next`` gives
    the impulse force for the current tick and counts the N_c samples down.
    """

    __slots__ = ("mass_kg", "period_s", "samples", "_left", "_force")

    def __init__(self, mass_kg: float, period_s: float, samples: int) -> None:
        self.mass_kg, self.period_s, self.samples = mass_kg, period_s, samples
        self._left = 0
        self._force = [0.0, 0.0, 0.0]

    def trigger(self, direction: list[float] | tuple[float, ...], approach_speed_m_per_s: float) -> None:
        """Start the onset impulse against ``direction`` for an approach speed (eq 7.1–7.2)."""
        if self.samples <= 0 or approach_speed_m_per_s <= 0.0:
            return
        mag = self.mass_kg * approach_speed_m_per_s / (self.period_s * self.samples)
        self._force = [direction[0] * mag, direction[1] * mag, direction[2] * mag]
        self._left = self.samples

    def next(self) -> tuple[float, float, float]:
        """This sample's impulse force (N), zero once it has run its samples."""
        if self._left <= 0:
            return (0.0, 0.0, 0.0)
        self._left -= 1
        f = self._force
        return (f[0], f[1], f[2])
