"""Simulated users: a hand + device of mass mh with arm impedance toward an intent.

The thesis models each user and device as a point mass mh driven by the exogenous force
f_h (Ch 3.3, Appendix A.1–A.2). A real hand is also pulled toward where the person wants
it and damps its own motion, so the default user has arm stiffness and damping toward an
intended trajectory; the ``linear`` user (no arm) is exactly the thesis's model. Force on
the hand: f = k_arm (x_intent − x) + b_arm (v_intent − v) + f_exo + f_device, integrated by
the ZOH of a mass (eq A.5); f_device is what the site rendered one period earlier (eq
A.6–A.7). Why the impedance: ``docs/engine.md`` (simulated users).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, Sequence

from . import defaults as D
from .integrator import zoh_step
from .vec import ZERO3, Vec3

__all__ = ["Vec3", "HandCommand", "Behaviour", "SimulatedHand", "ZERO3", "hold", "Steerable",
           "arm_impedance"]


def arm_impedance(stiffness_n_per_m: float | None,
                  damping_n_s_per_m: float | None) -> tuple[float, float]:
    """(k_arm, b_arm) of an impedance user: a site's stated hand, else the default arm."""
    k = D.ARM_STIFFNESS_N_PER_M if stiffness_n_per_m is None else float(stiffness_n_per_m)
    b = D.ARM_DAMPING_N_S_PER_M if damping_n_s_per_m is None else float(damping_n_s_per_m)
    return k, b


@dataclass(frozen=True)
class HandCommand:
    """What the simulated person wants at one instant."""

    intent_position_m: Vec3
    intent_velocity_m_per_s: Vec3 = ZERO3
    exogenous_force_n: Vec3 = ZERO3


class Behaviour(Protocol):
    """A person's plan: the command at time ``t_s`` since the start of the run."""

    def command(self, t_s: float) -> HandCommand: ...


@dataclass(frozen=True)
class _Hold:
    position_m: Vec3

    def command(self, t_s: float) -> HandCommand:
        return HandCommand(self.position_m)


def hold(position_m: Sequence[float]) -> Behaviour:
    """A person who keeps the hand where it is (zero intent velocity, no push)."""
    x, y, z = position_m
    return _Hold((float(x), float(y), float(z)))


class Steerable:
    """A person steered by a pointer: ``plan``'s command while ``target`` is ``None``,
    else a hold at ``target`` (the viewer's gizmo). The arm impedance pulls the hand
    there and the hand still feels the rendered force, so a dragged hand moves smoothly
    and the dampers see a real velocity. Used by the site loop and the offline viewer."""

    __slots__ = ("plan", "target")

    def __init__(self, plan: Behaviour) -> None:
        self.plan = plan
        self.target: Vec3 | None = None

    def command(self, t_s: float) -> HandCommand:
        """The target as a hold if set, else the plan's command at ``t_s``."""
        target = self.target
        return self.plan.command(t_s) if target is None else HandCommand(target)


class SimulatedHand:
    """Mass mh with arm impedance, stepped by the ZOH of a mass (eq A.5).

    ``position``/``velocity`` are plain lists of 3 floats, mutated in place, so the 1 kHz
    loop reads them without allocation.
    """

    __slots__ = ("mass_kg", "stiffness_n_per_m", "damping_n_s_per_m", "control_period_s",
                 "position", "velocity", "_force")

    def __init__(
        self,
        *,
        mass_kg: float = D.HAND_MASS_KG,
        position_m: Sequence[float] = ZERO3,
        stiffness_n_per_m: float = D.ARM_STIFFNESS_N_PER_M,
        damping_n_s_per_m: float = D.ARM_DAMPING_N_S_PER_M,
        control_period_s: float = D.CONTROL_PERIOD_S,
    ) -> None:
        if mass_kg <= 0:
            raise ValueError(f"mass_kg must be > 0, got {mass_kg}")
        self.mass_kg = float(mass_kg)
        self.stiffness_n_per_m = float(stiffness_n_per_m)
        self.damping_n_s_per_m = float(damping_n_s_per_m)
        self.control_period_s = float(control_period_s)
        self.position = [float(c) for c in position_m]
        self.velocity = [0.0, 0.0, 0.0]
        self._force = [0.0, 0.0, 0.0]

    @classmethod
    def linear(cls, *, mass_kg: float, position_m: Sequence[float] = ZERO3,
               control_period_s: float = D.CONTROL_PERIOD_S) -> "SimulatedHand":
        """The thesis's user: a pure mass driven only by f_h and the device force."""
        return cls(mass_kg=mass_kg, position_m=position_m, stiffness_n_per_m=0.0,
                   damping_n_s_per_m=0.0, control_period_s=control_period_s)

    def step(self, command: HandCommand, device_force_n: Sequence[float],
             dt_s: float | None = None) -> None:
        """Advance one period under the arm, the exogenous and the device force."""
        k, b = self.stiffness_n_per_m, self.damping_n_s_per_m
        xi, vi, fe = command.intent_position_m, command.intent_velocity_m_per_s, command.exogenous_force_n
        x, v, f = self.position, self.velocity, self._force
        for a in range(3):
            f[a] = k * (xi[a] - x[a]) + b * (vi[a] - v[a]) + fe[a] + device_force_n[a]
        zoh_step(x, v, f, self.mass_kg, self.control_period_s if dt_s is None else dt_s)
