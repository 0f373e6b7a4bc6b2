"""Integration of point masses by the zero-order hold of the force (eq A.5).

With the force held constant over the control period T (which is exactly what a sampled
controller applies), the motion over the period is solved exactly:

    x ← x + T·v + T²/(2m)·f,    v ← v + (T/m)·f.

This is the discretisation of the thesis's model (Appendix A.1.2), so the engine and the
linear analysis share one discrete-time system. Its energy behaviour (exact under a
constant force; a sampled spring gains energy unless damped): ``docs/engine.md``.
"""

from __future__ import annotations

__all__ = ["zoh_step", "zoh_step_1d"]


def zoh_step(x: list[float], v: list[float], f: list[float] | tuple[float, ...],
             mass_kg: float, dt_s: float) -> None:
    """In place: one ZOH step of a 3-D point mass (eq A.5)."""
    h = 0.5 * dt_s * dt_s / mass_kg
    g = dt_s / mass_kg
    f0, f1, f2 = f[0], f[1], f[2]
    x[0] += dt_s * v[0] + h * f0
    x[1] += dt_s * v[1] + h * f1
    x[2] += dt_s * v[2] + h * f2
    v[0] += g * f0
    v[1] += g * f1
    v[2] += g * f2


def zoh_step_1d(x: float, v: float, f: float, mass_kg: float, dt_s: float) -> tuple[float, float]:
    """One ZOH step of a 1-D point mass; returns the new (x, v)."""
    return x + dt_s * v + 0.5 * dt_s * dt_s / mass_kg * f, v + dt_s / mass_kg * f
